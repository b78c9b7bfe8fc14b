//! visage: facial animation transfer from 2D video onto 3D face meshes.
//!
//! Zhao & Tai, *Subtle Facial Animation Transfer from 2D Videos to 3D Faces
//! with Laplacian Deformation*, on Au et al. 2006's dual Laplacian editing.
//! The paper, the algorithm spec and every work the code cites are in the
//! repository's `docs/` (`paper.md`, `algorithms.md`, `references.md`); the
//! module map, written once, is `docs/architecture.md`.
//!
//! The layers, each using only those before it: [`engine`] (no HTTP, no
//! images), [`track`] (video frames to points), [`face`] (face detection
//! and 468 landmarks on frame images), [`output`] (glTF, clips,
//! rendering), [`samples`] (the built-in faces and clips), [`service`]
//! (HTTP, thin). The `visage bench` and `visage demo` tools live in the
//! binary, outside this API.
#![forbid(unsafe_code)]
#![warn(missing_docs)]
// `!(x > t)` is deliberate throughout: it is true for NaN, which must fail the check.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod engine;
pub mod face;
pub mod output;
pub mod samples;
pub mod service;
pub mod track;
