//! Building a session, stage by stage, each stage a function returning what
//! the next needs: weld (seam copies merged, handles and anchors resolved),
//! components (the solve mesh), operators, assembly, factorisation
//! (symbolic and numeric, in [`Factor::within`]) and the contraction rate.

use super::mesh_stage::{SolveMesh, solve_mesh, weld};
use super::rows::{PackedRows, ResidualTerms, add_gt_b, assemble_normal, handle_rows};
use super::{BuildTimings, DeformationSession, SessionSummary, Shape, Workspace};
use crate::deform::factor::Factor;
use crate::deform::{
    Attachment, ConstraintKind, DeformError, DeformOptions, Domain, FactorPrecision, Ordering,
};
use crate::geom::norm;
use crate::index::{FreeUnknown, HandleId, SolveVertex};
use crate::laplacian::cotan::{apply, cotan_laplacian};
use crate::laplacian::dual::{DualLaplacian, three_colourable};
use crate::laplacian::topology::FaceAdjacency;
use crate::laplacian::uniform_rows;
use crate::mesh::Mesh;
use sprs::CsMat;
use std::time::Instant;

/// Stage 3, operators: the shape rows and the regulariser.
struct Operators {
    shape: Shape,
    /// The uniform Laplacian rows `L_u` when the regulariser is on.
    lu: Option<CsMat<f64>>,
    regularizer: f64,
    colourable: bool,
    degenerate: usize,
    boundary_edges: usize,
    nonmanifold_edges: usize,
}

/// Stage 4, assembly: the normal matrix over the free unknowns.
struct Assembly {
    free_of: Vec<Option<FreeUnknown>>,
    n_free: usize,
    const_rhs: Vec<[f64; 3]>,
    coupling: Vec<Vec<(FreeUnknown, f64)>>,
    /// Upper triangle, CSC.
    upper: CsMat<f64>,
    /// `w_a`, the anchors' weight.
    anchor_weight: f64,
}

fn ms_since(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

impl DeformationSession {
    /// Builds and factors a session whose handles are the vertices
    /// `features`.
    ///
    /// `features` and `anchors` are upload-order vertex indices. Components
    /// of the welded mesh that hold no feature stay at rest.
    ///
    /// # Errors
    /// [`DeformError`] naming the field and index at fault, or
    /// [`DeformError::Factor`] when the system is singular.
    pub fn new(
        mesh: &Mesh,
        features: &[usize],
        anchors: &[usize],
        options: DeformOptions,
    ) -> Result<DeformationSession, DeformError> {
        let attachments: Vec<Attachment> =
            features.iter().map(|&v| Attachment::Vertex(v)).collect();
        Self::build(mesh, "features", &attachments, anchors, options)
    }

    /// Builds and factors a session whose handles are surface points
    /// (`attachments`, e.g. landmarks): vertices, or points inside triangles
    /// given by barycentric weights. Several handles may share a vertex with
    /// soft constraints; with hard constraints each handle is snapped to its
    /// heaviest vertex and they must be distinct.
    ///
    /// # Errors
    /// As [`DeformationSession::new`], naming `field`.
    pub fn with_attachments(
        mesh: &Mesh,
        field: &'static str,
        attachments: &[Attachment],
        anchors: &[usize],
        options: DeformOptions,
    ) -> Result<DeformationSession, DeformError> {
        Self::build(mesh, field, attachments, anchors, options)
    }

    fn build(
        mesh: &Mesh,
        field: &'static str,
        attachments: &[Attachment],
        anchors: &[usize],
        options: DeformOptions,
    ) -> Result<DeformationSession, DeformError> {
        let t_start = Instant::now();
        options.validate()?;
        mesh.validate(&crate::mesh::MeshLimits {
            max_vertices: usize::MAX,
            max_triangles: usize::MAX,
        })?;
        if attachments.is_empty() {
            return Err(DeformError::NoFeatures);
        }
        let welded = weld(mesh, field, attachments, anchors, &options)?;
        let sm = solve_mesh(mesh, &welded);
        let weld_ms = ms_since(t_start);
        let t_ops = Instant::now();
        let mut ops = operators(&sm, &options)?;
        let operators_ms = ms_since(t_ops);
        let t_asm = Instant::now();
        let asm = assemble(&sm, &ops, &options);
        let assembly_ms = ms_since(t_asm);
        let mut factor = factorise(&asm, &sm.v0, &options)?;
        let single = options.factor_precision == FactorPrecision::Single;
        let free_of = (asm.n_free != sm.v0.len()).then_some(&asm.free_of[..]);
        let residual = (single && factor.narrow_to_single()).then(|| ResidualTerms {
            shape: PackedRows::new(ops.shape.rows(), free_of),
            regularizer: ops.lu.take().map(|l| {
                let t = apply(&l, &sm.v0);
                (PackedRows::new(&l, free_of), ops.regularizer, t)
            }),
            anchors: sm.anchors.clone(),
            anchor_w2: asm.anchor_weight * asm.anchor_weight,
        });
        let summary = SessionSummary {
            uploaded_vertices: mesh.positions.len(),
            welded_vertices: welded.weld.positions.len(),
            solve_vertices: sm.v0.len(),
            triangles: mesh.triangles.len(),
            components: sm.components,
            held_components: sm.held.clone(),
            features: attachments.len(),
            anchors: sm.anchors.len(),
            factor_nnz: factor.nnz(),
            factor_bytes: factor.bytes(),
            session_bytes: session_bytes(mesh, &sm, &ops, &asm, &factor, residual.as_ref()),
            degenerate_triangles: ops.degenerate,
            collapsed_triangles: welded.weld.collapsed_triangles,
            boundary_edges: ops.boundary_edges,
            nonmanifold_edges: ops.nonmanifold_edges,
            boundary_rows: match &ops.shape {
                Shape::Dual(d) => d.boundary_rows,
                Shape::Primal { .. } => 0,
            },
            three_colourable: ops.colourable,
            regularizer: ops.regularizer,
            tolerance: options.tolerance * sm.diagonal,
            diagonal: sm.diagonal,
            contraction_rate: 0.0,
            plain_contraction_rate: 0.0,
            slow_region_vertices: 0,
            response_columns: 0,
            timings: BuildTimings {
                weld_ms,
                operators_ms,
                assembly_ms,
                symbolic_ms: factor.symbolic_ms,
                numeric_ms: factor.numeric_ms,
                contraction_ms: 0.0,
                response_ms: 0.0,
                total_ms: ms_since(t_start),
            },
        };
        let mut session = DeformationSession {
            tolerance: options.tolerance * sm.diagonal,
            options,
            rest_upload: mesh.positions.clone(),
            solve_of_upload: sm.solve_of_upload,
            seam_offset: sm.seam_offset,
            centre: sm.centre,
            v0: sm.v0,
            triangles: sm.triangles,
            shape: ops.shape,
            handles: sm.handles,
            free_of: asm.free_of,
            n_free: asm.n_free,
            coupling: asm.coupling,
            const_rhs: asm.const_rhs,
            factor,
            residual,
            slow: None,
            response: None,
            contraction: 0.0,
            summary,
        };
        let t_rate = Instant::now();
        let (plain, step) = session.measure_contraction();
        let plain_cost = probe_cost(plain, ms_since(t_rate));
        session.contraction = plain;
        session.summary.plain_contraction_rate = plain;
        session.add_slow_region(plain, plain_cost, step);
        session.summary.contraction_rate = session.contraction;
        let rate_ms = ms_since(t_rate);
        session.summary.timings.contraction_ms = rate_ms;
        let t_response = Instant::now();
        session.add_response();
        let response_ms = ms_since(t_response);
        session.summary.timings.response_ms = response_ms;
        session.summary.timings.total_ms += rate_ms + response_ms;
        Ok(session)
    }

    /// Measures the fixed point's response to each handle (when the
    /// options ask for it and the handle set is sparse), on every core.
    fn add_response(&mut self) {
        if !self.options.start_response {
            return;
        }
        let threads = std::thread::available_parallelism().map_or(1, std::num::NonZero::get);
        self.response = self.measure_response(threads);
        if let Some(r) = &self.response {
            self.summary.session_bytes += r.bytes();
            self.summary.response_columns = r.columns();
        }
    }

    /// Puts in the slow region found from the plain probe's last `step`
    /// when it lowers the measured rate below `plain` and the time per
    /// decade of error below [`SLOW_REGION_GAIN`] of the plain map's
    /// (`plain_cost`, from [`probe_cost`]; twelve more solves).
    fn add_slow_region(&mut self, plain: f64, plain_cost: f64, step: Option<Vec<f64>>) {
        if !(plain > 0.0 && self.options.slow_region) {
            return;
        }
        let Some(region) = step.and_then(|s| self.slow_region(&s)) else {
            return;
        };
        let (bytes, vertices) = (region.bytes(), region.vertices);
        self.slow = Some(region);
        let t = Instant::now();
        let (rate, _) = self.measure_contraction();
        let cost = probe_cost(rate, ms_since(t));
        if rate > 0.0 && rate < plain && cost < SLOW_REGION_GAIN * plain_cost {
            self.contraction = rate;
            self.summary.slow_region_vertices = vertices;
            self.summary.session_bytes += bytes;
        } else {
            self.slow = None;
        }
    }

    /// Measures the contraction rate of the iteration map: a probe
    /// frame (every handle moved by up to 2 % of the diagonal, a smooth
    /// function of its rest position: a tilt plus low-frequency waves) is
    /// iterated without acceleration, and the rate is the mean residual
    /// ratio of the last four of twelve steps, when the fast modes have died
    /// out; and the last step (flattened free unknowns), which the slow modes
    /// dominate. Costs twelve solves at build.
    ///
    /// The probe is smooth because faces move smoothly: an earlier probe
    /// that scattered each handle by its index crumpled the surface between
    /// MediaPipe's 407 handles and measured a rate of 0.880 there (0.750
    /// now), and made the slow region's block look useless (0.995).
    fn measure_contraction(&self) -> (f64, Option<Vec<f64>>) {
        const STEPS: usize = PROBE_STEPS;
        let d = 0.02 * self.summary.diagonal;
        let rest: Vec<[f64; 3]> = self.handles.iter().map(|h| h.at(&self.v0)).collect();
        let r = rest
            .iter()
            .map(|p| norm(*p))
            .fold(0.0, f64::max)
            .max(f64::MIN_POSITIVE);
        let probe: Vec<[f64; 3]> = rest
            .iter()
            .map(|p| {
                let (x, y) = (p[0] / r, p[1] / r);
                [
                    d * (0.5 * (2.0 * y + 1.7 * x + 0.4).sin()),
                    d * (x + 0.5 * (2.3 * x - 1.1 * y).cos()),
                    d * 0.3 * (1.9 * x + 0.9 * y).sin(),
                ]
            })
            .collect();
        let mut ws = Workspace::default();
        let mut residuals = Vec::with_capacity(STEPS);
        if self
            .solve_inner(&probe, None, None, &mut ws, Some((&mut residuals, STEPS)))
            .is_err()
            || residuals.len() < STEPS
        {
            return (0.0, None);
        }
        let (a, b) = (residuals[STEPS - 5], residuals[STEPS - 1]);
        if !(a > 0.0 && b.is_finite()) || b == 0.0 {
            return (0.0, None);
        }
        ((b / a).powf(0.25).min(0.995), Some(ws.take_last_step()))
    }
}

/// Steps of the contraction probe.
const PROBE_STEPS: usize = 12;

/// The slow region's block is kept only when it brings the time per decade
/// of error below this share of the plain map's. A margin, so that timing
/// noise does not flip the choice: on the ICT face with 16 features the
/// block takes it to about a quarter; with MediaPipe's 407 handles its
/// 1,957-vertex block made each step about 1.7× dearer for a rate of 0.644
/// against 0.750, about 10 % more time per decade (Megamind: 26.2 against
/// 20.2 ms a frame), so it is dropped.
const SLOW_REGION_GAIN: f64 = 0.8;

/// Milliseconds per decade of error of a map contracting at `rate` whose
/// probe of [`PROBE_STEPS`] steps took `probe_ms`: step time ÷ −log₁₀ ρ
/// (infinite when the map does not contract).
fn probe_cost(rate: f64, probe_ms: f64) -> f64 {
    if rate > 0.0 && rate < 1.0 {
        probe_ms / PROBE_STEPS as f64 / -rate.log10()
    } else {
        f64::INFINITY
    }
}

/// Stage 3: the shape rows (dual or primal Laplacian), degeneracy and
/// colourability checks, and the uniform regulariser when needed.
fn operators(sm: &SolveMesh, options: &DeformOptions) -> Result<Operators, DeformError> {
    let (v0, triangles) = (&sm.v0, &sm.triangles);
    let ns = v0.len();
    let shape = match options.domain {
        Domain::Dual => Shape::Dual(DualLaplacian::new(v0, triangles, options.boundary)),
        Domain::Primal => {
            let l = cotan_laplacian(v0, triangles, options.cotan_clamp);
            let rest = apply(&l.matrix, v0);
            Shape::Primal {
                rows: l.matrix,
                rest,
            }
        }
    };
    let primal_adjacency;
    let adjacency = match &shape {
        Shape::Dual(d) => &d.adjacency,
        Shape::Primal { .. } => {
            primal_adjacency = FaceAdjacency::new(triangles);
            &primal_adjacency
        }
    };
    let (boundary_edges, nonmanifold_edges) =
        (adjacency.boundary_edges, adjacency.nonmanifold_edges);
    let degenerate = triangles
        .iter()
        .filter(|t| crate::laplacian::is_degenerate(t.map(|i| v0[i as usize])))
        .count();
    if !triangles.is_empty() && degenerate == triangles.len() {
        return Err(DeformError::NoUsableTriangle(degenerate));
    }
    let colourable = three_colourable(ns, triangles, adjacency);
    let regularizer = if colourable {
        options.regularizer.max(1e-6)
    } else {
        options.regularizer
    };
    let lu = (regularizer > 0.0).then(|| uniform_rows(ns, triangles));
    Ok(Operators {
        shape,
        lu,
        regularizer,
        colourable,
        degenerate,
        boundary_edges,
        nonmanifold_edges,
    })
}

/// Per solve vertex, its free unknown: every vertex but the hard handles.
fn free_unknowns(sm: &SolveMesh, hard: bool) -> (Vec<Option<FreeUnknown>>, usize) {
    let ns = sm.v0.len();
    let mut handle_at: Vec<Option<HandleId>> = vec![None; ns];
    if hard {
        for (k, h) in sm.handles.iter().enumerate() {
            handle_at[h.v[0].get()] = Some(HandleId::new(k));
        }
    }
    let mut n_free = 0;
    let free_of = handle_at
        .iter()
        .map(|h| {
            h.is_none().then(|| {
                n_free += 1;
                FreeUnknown::new(n_free - 1)
            })
        })
        .collect();
    (free_of, n_free)
}

/// Stage 4: the normal matrix `GᵀG + εL_uᵀL_u + w_h²S_HᵀS_H + w_a²S_A`
/// over the free unknowns (upper triangle), its constant right-hand side,
/// and in hard mode each handle's coupling column.
fn assemble(sm: &SolveMesh, ops: &Operators, options: &DeformOptions) -> Assembly {
    let hard = options.constraints == ConstraintKind::Hard;
    let (free_of, n_free) = free_unknowns(sm, hard);
    let mut const_rhs = vec![[0.0; 3]; n_free];
    let mut diag_add = vec![0.0f64; n_free];
    let mut blocks: Vec<(&CsMat<f64>, f64)> = vec![(ops.shape.rows(), 1.0)];
    if let Some(lu) = &ops.lu {
        blocks.push((lu, ops.regularizer));
        let luv0 = apply(lu, &sm.v0);
        add_gt_b(lu, &luv0, ops.regularizer, Some(&free_of), &mut const_rhs);
    }
    let wh2 = options.handle_weight * options.handle_weight;
    let handle_rows = (!hard).then(|| handle_rows(&sm.handles, sm.v0.len()));
    if let Some(rows) = &handle_rows {
        blocks.push((rows, wh2));
    }
    let wa = options.anchor_weight.unwrap_or(options.handle_weight);
    for &a in &sm.anchors {
        if let Some(f) = free_of[a.get()] {
            diag_add[f.get()] += wa * wa;
            let p = sm.v0[a.get()];
            for (r, x) in const_rhs[f.get()].iter_mut().zip(p) {
                *r += wa * wa * x;
            }
        }
    }
    let mut coupling = vec![Vec::new(); sm.handles.len()];
    let constrained: Vec<SolveVertex> = if hard {
        sm.handles.iter().map(|h| h.v[0]).collect()
    } else {
        Vec::new()
    };
    let upper = assemble_normal(
        &blocks,
        &free_of,
        n_free,
        &diag_add,
        &constrained,
        &mut coupling,
    );
    Assembly {
        free_of,
        n_free,
        const_rhs,
        coupling,
        upper,
        anchor_weight: wa,
    }
}

/// Stages 5 and 6: the symbolic analysis (AMD or nested dissection) and
/// the numeric Cholesky factorisation, refused past the byte budget.
fn factorise(
    asm: &Assembly,
    v0: &[[f64; 3]],
    options: &DeformOptions,
) -> Result<Factor, DeformError> {
    Ok(match options.ordering {
        Ordering::Amd => Factor::within(&asm.upper, None, options.max_factor_bytes)?,
        Ordering::NestedDissection => {
            let coords: Vec<[f64; 3]> = asm
                .free_of
                .iter()
                .zip(v0)
                .filter(|(f, _)| f.is_some())
                .map(|(_, p)| *p)
                .collect();
            Factor::within(
                &asm.upper,
                Some(&crate::deform::ordering::nested_dissection(
                    &asm.upper, &coords,
                )),
                options.max_factor_bytes,
            )?
        }
    })
}

/// Approximate bytes the session holds.
fn session_bytes(
    mesh: &Mesh,
    sm: &SolveMesh,
    ops: &Operators,
    asm: &Assembly,
    factor: &Factor,
    residual: Option<&ResidualTerms>,
) -> usize {
    let shape = &ops.shape;
    let shape_bytes = shape.rows().nnz() * 16 + shape.rest().len() * 24 + shape.rows().rows() * 40;
    factor.bytes()
        + residual.map_or(0, ResidualTerms::bytes)
        + shape_bytes
        + mesh.positions.len() * (24 + 4 + 12)
        + sm.v0.len() * (24 + 8 + 4)
        + sm.triangles.len() * 12
        + asm.n_free * 24
        + asm.coupling.iter().map(|c| c.len() * 16).sum::<usize>()
}
