//! A sequence of displacement frames solved on the bare session, in order
//! and warm-chained: the engine without the pipeline (the bench's solver
//! timings and the sample clip's ground truth). Clients' clips go through
//! the pipeline (`engine::pipeline::solve_clip`), which is above this module.

use super::{DeformError, DeformationSession, Frame, Workspace};

/// Solves `displacements` (per frame, per feature, mesh units) in order,
/// one warm-chained chunk per thread (the first frame of a chunk starts
/// cold; every frame converges to the same tolerance).
///
/// # Errors
/// The first frame's [`DeformError`], if any.
pub fn solve_sequence(
    session: &DeformationSession,
    displacements: &[Vec<[f64; 3]>],
    threads: usize,
) -> Result<Vec<Frame>, DeformError> {
    crate::cancel::in_chunks(
        displacements,
        threads,
        |_, chunk| {
            let mut ws = Workspace::default();
            let mut out: Vec<Frame> = Vec::with_capacity(chunk.len());
            for d in chunk {
                crate::cancel::check()?;
                let f = session.solve(d, out.last().map(|f| &f.warm), &mut ws)?;
                out.push(f);
            }
            Ok(out)
        },
        |_| DeformError::WorkerFailed,
    )
}
