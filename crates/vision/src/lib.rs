//! visage's vision layer: points on frame images.
//!
//! [`track`] follows points through video frames (pyramidal Lucas–Kanade
//! with drift correction); [`face`] finds faces and their 468 landmarks
//! (MediaPipe's models on our own TFLite loader). Both hand their points to
//! the engine's frame pipeline (`visage_engine::pipeline`).
//!
//! Conventions: image points are pixels, origin top-left, y down.

pub mod face;
pub mod track;
