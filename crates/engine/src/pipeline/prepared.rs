//! A frame between its two halves: the handles' displacements, their
//! mask and the head pose, before the solve.

use super::{HeadPose, Quality, RigFrame};

/// A frame's displacements before its solve (`Rig::prepare`): what
/// [`RigFrame`] carries beyond the solve's answer.
#[derive(Debug, Clone)]
pub(super) struct Prepared {
    /// Per handle, mesh units.
    pub(super) displacements: Vec<[f64; 3]>,
    /// Per handle, whether it was measured.
    pub(super) present: Vec<bool>,
    pub(super) quality: Quality,
    pub(super) head_pose: Option<HeadPose>,
    /// Whether the input had depth.
    pub(super) depth: bool,
    /// Whether the solve starts from the stream's last answer.
    pub(super) warm_start: bool,
}

/// A solved frame's handle displacements, measured mask and head pose:
/// what its solve took, kept so that the frame can be solved again without
/// its input ([`super::solve_handle_frames`]; a track's clip). About 25
/// bytes a handle.
#[derive(Debug, Clone)]
pub struct HandleFrame(Prepared);

impl HandleFrame {
    /// The frame as its solve takes it.
    pub(super) fn prepared(&self) -> &Prepared {
        &self.0
    }

    /// Bytes held (for memory accounting and bounds).
    pub fn bytes(&self) -> usize {
        let p = &self.0;
        std::mem::size_of::<Self>()
            + p.displacements.len() * std::mem::size_of::<[f64; 3]>()
            + p.present.len()
            + (p.quality.outliers.len() + p.quality.missing.len()) * std::mem::size_of::<usize>()
    }
}

impl RigFrame {
    /// What this frame's solve took ([`HandleFrame`]); solved again, it
    /// starts from the previous frame's answer.
    pub fn handle_frame(&self) -> HandleFrame {
        HandleFrame(Prepared {
            displacements: self.displacements.clone(),
            present: self.measured.clone(),
            quality: self.quality.clone(),
            head_pose: self.head_pose,
            depth: self.depth,
            warm_start: true,
        })
    }
}
