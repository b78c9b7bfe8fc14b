//! The pose model: the handles' rest positions in camera axes, their rigidity priors, the
//! expression model at the handles and the projection; what every pose fit of a rig reads.

use super::{HeadPose, RigConfig, RigError, RigidityPrior, input};
use crate::expression::{self, FaceFrame, HandleModel};
use crate::index::{HandleId, PointId};
use crate::pose::{self, Projection};

/// What every pose fit of a rig reads: the handles' rest positions in camera axes, their
/// rigidity priors, the expression model at the handles and the projection. Built once with the
/// rig; frames and references only read it.
#[derive(Debug)]
pub(super) struct PoseModel {
    /// Rows: the mesh's right, up and toward-camera directions; mesh to
    /// camera axes.
    pub(super) basis: nalgebra::Matrix3<f64>,
    /// Per handle: rest position in camera axes, mesh units.
    pub(super) model_cam: Vec<[f64; 3]>,
    /// Per handle: rigidity prior for the pose fit (unitless, the largest about 1).
    pub(super) prior: Vec<f64>,
    /// The expression model at the handles, camera axes, mesh units (the
    /// joint fit's basis).
    pub(super) expression: HandleModel,
    /// The joint fit's noise: what the basis does not explain, mesh units.
    pub(super) expression_noise: f64,
    /// Weak perspective, or the session's camera.
    pub(super) projection: Projection,
}

impl PoseModel {
    /// The pose model of handles at rest positions `model` (mesh units, mesh axes) with the mouth
    /// corners `mouth`, under the rig's projection settings, with the learned rigidity prior (see
    /// [`PoseModel::apply_rigidity`]).
    ///
    /// # Errors
    /// [`RigError`] for a camera that cannot be used, or a shipped expression model that fails
    /// its check.
    pub(super) fn new(
        model: &[[f64; 3]],
        mouth: [HandleId; 2],
        config: &RigConfig,
    ) -> Result<PoseModel, RigError> {
        let (expression, face_frame) = handle_expression(model, mouth, config)?;
        let prior = rigidity_priors(model, &expression, &face_frame);
        let projection = projection(config)?;
        let basis = camera_basis(config);
        let model_cam: Vec<[f64; 3]> = model.iter().map(|&p| mat_apply(&basis, p)).collect();
        let expression_noise = EXPRESSION_NOISE * face_frame.width;
        let expression = HandleModel {
            basis: expression
                .basis
                .iter()
                .map(|b| b.iter().map(|&v| mat_apply(&basis, v)).collect())
                .collect(),
            ..expression
        };
        Ok(PoseModel {
            basis,
            model_cam,
            prior,
            expression,
            expression_noise,
            projection,
        })
    }

    /// Applies a given [`RigidityPrior`] to each handle's learned prior (`point_of_handle`: each
    /// handle's input point, the ids the prior's list names). The rig applies it after fitting
    /// its own reference, which keeps the learned prior.
    pub(super) fn apply_rigidity(&mut self, point_of_handle: &[PointId], rigidity: &RigidityPrior) {
        let given =
            |list: &[(usize, f64)], id: usize| list.iter().find(|w| w.0 == id).map_or(0.0, |w| w.1);
        let weight = |id: usize, learned: f64| match rigidity {
            RigidityPrior::Learned => learned,
            RigidityPrior::Given(list) => given(list, id),
            RigidityPrior::LearnedPlus(list) => learned + given(list, id),
        };
        let priors: Vec<f64> = point_of_handle
            .iter()
            .zip(&self.prior)
            .map(|(p, &w)| {
                let x = weight(p.get(), w);
                if x.is_finite() && x > 0.0 { x } else { 0.0 }
            })
            .collect();
        self.prior = priors;
    }

    /// Whether a frame with these points present (`dim` coordinates each)
    /// gets the joint pose-and-expression fit: at least
    /// [`OBSERVATIONS_PER_UNKNOWN`] numbers per unknown (the pose's 6 and
    /// the basis's coefficients). With fewer (16 points in 2D or 3D) the
    /// basis can mimic a head turn, so the pose is the plain robust fit
    /// (measured in `visage-bench`, "Pose apart from expression"); in 2D the
    /// expression is then fitted at that pose for its depth
    /// ([`Self::depth_basis`]).
    pub(super) fn joint_fit(&self, present: &[bool], dim: usize) -> bool {
        let n = present.iter().filter(|&&p| p).count();
        let unknowns = 6 + self.expression.basis.len();
        dim * n >= OBSERVATIONS_PER_UNKNOWN * unknowns
    }

    /// The expression model at the handles for the joint pose fit.
    pub(super) fn expression_basis(&self) -> pose::ExpressionBasis<'_> {
        pose::ExpressionBasis {
            components: &self.expression.basis,
            sigma: &self.expression.sigma,
            noise: self.expression_noise,
            alternations: pose::ALTERNATIONS,
            noise_from_fit: false,
            previous: None,
        }
    }

    /// The expression model for a dense rig's joint fit on a stream: the
    /// ridge's noise taken from the frame ([`pose::ExpressionBasis::noise_from_fit`])
    /// and the pull toward the stream's `previous` coefficients and their
    /// drift, when it has them.
    pub(super) fn dense_basis<'a>(
        &'a self,
        previous: Option<&'a (Vec<f64>, f64)>,
    ) -> pose::ExpressionBasis<'a> {
        pose::ExpressionBasis {
            noise_from_fit: true,
            previous: previous.map(|(c, d)| (&c[..], *d)),
            ..self.expression_basis()
        }
    }

    /// The expression model for a sparse rig's 2D points (fewer than
    /// [`Self::joint_fit`] needs): one alternation, so the pose is the plain
    /// robust fit (with few points the basis could mimic a head turn) and the
    /// coefficients are fitted at that pose, with [`SPARSE_DEPTH_NOISE`] times
    /// the joint fit's noise. Their depth is how the image motion is read
    /// under a turned head, so a depth motion is not taken for a sideways
    /// one; the mesh gets the in-plane reading with depth 0, as a head-on
    /// frame gives (measured in `visage-bench`, "Head pose with synthetic
    /// truth": the model's depth written to the mesh from 16 points made the
    /// held-out expressions worse than none).
    pub(super) fn depth_basis(&self) -> pose::ExpressionBasis<'_> {
        pose::ExpressionBasis {
            noise: SPARSE_DEPTH_NOISE * self.expression_noise,
            alternations: 1,
            ..self.expression_basis()
        }
    }

    /// The rigidity priors of the handles present (0 for the missing).
    pub(super) fn prior_of(&self, present: &[bool]) -> Vec<f64> {
        self.prior
            .iter()
            .zip(present)
            .map(|(&w, &p)| if p { w } else { 0.0 })
            .collect()
    }

    /// A pose relative to the reference, in camera axes, as the head pose in
    /// mesh axes.
    pub(super) fn to_head_pose(&self, rel: (nalgebra::Rotation3<f64>, [f64; 3], f64)) -> HeadPose {
        let bt = self.basis.transpose();
        let r = nalgebra::Rotation3::from_matrix_unchecked(bt * rel.0.matrix() * self.basis);
        let q = nalgebra::UnitQuaternion::from_rotation_matrix(&r);
        HeadPose {
            rotation: [q.i, q.j, q.k, q.w],
            translation: mat_apply(&bt, rel.1),
            scale: rel.2,
        }
    }
}

/// See [`PoseModel::joint_fit`].
const OBSERVATIONS_PER_UNKNOWN: usize = 4;

/// The ridge of a sparse rig's depth fit ([`PoseModel::depth_basis`]) against the
/// joint fit's noise: measured 0.15 / 0.3 / 0.5 / 1 in `visage-bench`
/// ("Head pose with synthetic truth", 16 features, 3D expressions, median
/// over the development expressions orthographic / lens: 0.186 / 0.188,
/// 0.177 / 0.197, 0.197 / 0.192, 0.203 / 0.207). 0.5 rather than 0.3 for
/// the real clip: on Megamind's 16 features (X–Y landmarks and four image
/// tracks) 0.3 raised the jitter 0–5 %, 0.5 by at most 2.6 % on one row.
const SPARSE_DEPTH_NOISE: f64 = 0.5;

/// The expression model at the handles ([`crate::expression`]), in the projection frame,
/// and the face frame it was carried over in.
fn handle_expression(
    model: &[[f64; 3]],
    mouth: [HandleId; 2],
    config: &RigConfig,
) -> Result<(HandleModel, FaceFrame), RigError> {
    let frame = FaceFrame::new(
        model[mouth[0].get()],
        model[mouth[1].get()],
        config.projection.right,
        config.projection.up,
    );
    let shipped = expression::model()?;
    Ok((shipped.at_handles(model, &frame), frame))
}

/// The joint pose-and-expression fit's noise, mouth widths: the size of
/// what the expression basis does not explain.
const EXPRESSION_NOISE: f64 = 0.01;

/// Per handle, its rigidity prior for the pose fit. Dense handle sets (at
/// least [`DENSE_HANDLES`]: MediaPipe's, a custom list spread over the face)
/// take the prior learned from how much the expression model's points move
/// ([`HandleModel::rigidity`]); sparse ones (16 features) keep the regions
/// of [`crate::landmarks::rigidity`]. On the ICT expressions the
/// learned prior is as good for 16 points, but on faces whose proportions
/// differ from ICT's (the procedural sample) the mouth-width face
/// coordinates carry a few points' weights badly, and with 16 points each
/// weight matters.
fn rigidity_priors(model: &[[f64; 3]], handles: &HandleModel, frame: &FaceFrame) -> Vec<f64> {
    if model.len() >= DENSE_HANDLES {
        return handles.rigidity(frame.width);
    }
    let [right, up, _] = frame.axes;
    model
        .iter()
        .map(|&p| crate::landmarks::rigidity(p, frame.mouth, frame.width, up, right))
        .collect()
}

/// Handles from which a rig counts as dense (see [`rigidity_priors`]).
pub(super) const DENSE_HANDLES: usize = 28;

/// The pose fit's projection: weak perspective, or the session's camera.
fn projection(config: &RigConfig) -> Result<Projection, RigError> {
    let Some(c) = config.camera else {
        return Ok(Projection::Weak);
    };
    if !(c.focal_px.is_finite() && c.focal_px > 0.0) {
        return Err(input(
            "camera.focal_px",
            format!("{} must be positive (pixels)", c.focal_px),
        ));
    }
    let center = match (c.center, config.image_size) {
        (Some(cc), _) if cc.iter().all(|x| x.is_finite()) => cc,
        (Some(_), _) => return Err(input("camera.center", "must be finite pixels")),
        (None, Some((w, h))) => [f64::from(w) / 2.0, f64::from(h) / 2.0],
        (None, None) => {
            return Err(input(
                "camera.center",
                "is required when the session has no reference image (its centre is the default)",
            ));
        }
    };
    Ok(Projection::Perspective {
        focal_px: c.focal_px,
        center,
    })
}

/// Mesh to camera axes: rows right, up (made orthogonal to right), right × up.
fn camera_basis(config: &RigConfig) -> nalgebra::Matrix3<f64> {
    let right = crate::geom::normalize_or(config.projection.right, [1.0, 0.0, 0.0]);
    let up = crate::geom::normalize_or(config.projection.up, [0.0, 1.0, 0.0]);
    let up_o = crate::geom::normalize_or(
        crate::geom::sub(up, crate::geom::scale(right, crate::geom::dot(up, right))),
        up,
    );
    let toward = crate::geom::cross(right, up_o);
    nalgebra::Matrix3::new(
        right[0], right[1], right[2], up_o[0], up_o[1], up_o[2], toward[0], toward[1], toward[2],
    )
}

/// `m p`: a point carried by a 3×3 matrix (mesh to camera axes, or back with the transpose).
pub(super) fn mat_apply(m: &nalgebra::Matrix3<f64>, p: [f64; 3]) -> [f64; 3] {
    let q = m * nalgebra::Vector3::from(p);
    [q.x, q.y, q.z]
}
