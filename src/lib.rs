//! visage: facial animation transfer from 2D video onto 3D face meshes.
//!
//! Zhao & Tai, *Subtle Facial Animation Transfer from 2D Videos to 3D Faces
//! with Laplacian Deformation*, on Au et al. 2006's dual Laplacian editing.
//! The paper, the algorithm spec and every work the code cites are in the
//! repository's `docs/` (`paper.md`, `algorithms.md`, `references.md`); the
//! crate graph and module map, written once, are `docs/architecture.md`.
//!
//! The layers are crates, each using only those before it:
//! `visage-engine` ([`engine`]: no HTTP, no images), `visage-vision`
//! ([`track`]: video frames to points; [`face`]: faces and their 468
//! landmarks), `visage-output` ([`output`]: glTF, clips, weights,
//! rendering). This crate adds [`samples`] (the built-in faces and clips)
//! and [`service`] (HTTP, thin), and re-exports the layers under one name.
//! The bench is its own crate, `visage-bench`.

pub use visage_engine as engine;
pub use visage_output as output;
pub use visage_vision::{face, track};

pub mod samples;
pub mod service;
