//! Pyramidal Lucas–Kanade feature tracking (Bouguet 2000, as OpenCV's
//! `calcOpticalFlowPyrLK`; spec §4), in floating point.
//!
//! Images are grey, `f32` intensities in 8-bit units (0–255), pixel centres
//! at integer coordinates, x right and y down. Defaults follow OpenCV: a
//! 21×21 window, 3 pyramid levels above the base, 30 iterations or 0.01 px,
//! minimum-eigenvalue threshold 1e-4 in OpenCV's units (0.1024 in true
//! (intensity/px)² units, spec §4.5).
//!
//! [`correct`] re-registers points against the reference image, so tracks
//! do not drift (see its docs).

mod correct;
mod image;
mod lk;
mod pyramid;
mod video;

pub use correct::{Affine, CorrectionParams};
pub use image::{DecodeError, GrayImage, decode, decode_rgb};
pub use lk::{PointStatus, TrackedPoint, Tracker, TrackerParams};
pub use pyramid::Pyramid;
pub use video::{ImageTrack, TrackSnapshot, TrackStatus};
