//! PNG and JPEG frame decoding, with the pixel limit checked before decoding.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = visage::track::decode(data, 1 << 22);
});
