//! visage: facial animation transfer from 2D video onto 3D face meshes.
//!
//! Zhao & Tai, *Subtle Facial Animation Transfer from 2D Videos to 3D Faces
//! with Laplacian Deformation*, on Au et al. 2006's dual Laplacian editing.
//! The paper, the algorithm spec and every work the code cites are in the
//! repository's `docs/` (`paper.md`, `algorithms.md`, `references.md`).
//!
//! # Layout
//! * [`geom`]: small `[f64; 3]` helpers.
//! * [`mesh`]: the [`mesh::Mesh`] type, validation, OBJ / glTF / JSON import, welding.
//! * [`landmarks`]: landmark schemes (MediaPipe, iBUG 68, custom) and the automatic MediaPipe correspondence.
//! * [`laplacian`]: cotangent (primal) and dual Laplacian operators.
//! * [`deform`]: [`deform::DeformationSession`], factor once, solve per frame.
//! * [`transfer`]: 2D image measurements (pixels, y down) to 3D handle displacements (mesh units, y up).
//! * [`pose`]: robust head-pose fits (weak perspective, perspective, 3D similarity).
//! * [`pipeline`]: one frame from input to vertices: smoothing, head pose, transfer, solve ([`pipeline::Rig`]).
//! * [`smoothing`]: the One-Euro filter for point streams.
//! * [`render`]: software renderer for the sample video.
//! * [`sample`]: the built-in sample faces (ICT-FaceKit, procedural) with their 16 features and clips.
//! * [`animation`]: clips solved in order, encoded as morph targets (per frame, or an SVD basis).
//! * [`gltf_out`]: GLB writing (single frames, source-asset round trips).
//! * [`demo`]: `visage demo`, the whole pipeline offline on the sample clip.
//! * [`bench`](mod@bench): the `visage bench` table.
//! * [`track`]: image pyramid and pyramidal Lucas–Kanade tracking (pixels, y down).
//! * [`service`]: the HTTP service (axum), a thin layer over the above.
#![forbid(unsafe_code)]
#![warn(missing_docs)]
// `!(x > t)` is deliberate throughout: it is true for NaN, which must fail the check.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod animation;
pub mod bench;
pub mod cancel;
pub mod deform;
pub mod demo;
pub mod geom;
pub mod gltf_out;
pub mod landmarks;
pub mod laplacian;
pub mod mesh;
pub mod pipeline;
pub mod pose;
pub mod render;
pub mod sample;
pub mod service;
pub mod smoothing;
pub mod track;
pub mod transfer;
