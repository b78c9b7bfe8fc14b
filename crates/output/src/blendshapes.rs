//! Blendshape weights: the avatar's own morph targets fitted to a solved
//! frame, so a rigged avatar is driven by its ~52 numbers a frame instead of
//! every vertex.
//!
//! For a frame with solved positions `p` (upload order, head frame, mesh
//! units) on a neutral `r`, the weights solve the bounded, ridged, area-
//! weighted least-squares problem
//!
//! ```text
//! min_w  Σ_i A_i |d_i − Σ_k w_k δ_{k,i}|²  +  μ Σ_h |d_h − Σ_k w_k δ_{k,h}|²  +  RIDGE · Σ_k S_kk w_k²
//!        subject to 0 ≤ w_k ≤ 1
//! ```
//!
//! with `d_i = p_i − r_i`, `δ_k` the `k`-th target's displacements, `A_i`
//! vertex `i`'s area (a third of its triangles', over the mean). The first
//! sum runs over the vertices some target moves (the face region): elsewhere
//! the residual does not depend on the weights. The second runs over the
//! session's handles that this frame measured (`d_h` at the attachment), in
//! x and y only when the input had no depth: they are where the input is
//! measured, so together they weigh [`HANDLE_SHARE`] times the surface
//! (`μ = HANDLE_SHARE · ΣA / #handles`; chosen on the bench's development
//! expressions, see `docs/performance.md`). `S` is the whole system matrix;
//! the ridge is relative to each target's own size, so it pulls every weight
//! toward 0 by the same 0.1 %, and keeps duplicate or collinear targets
//! solvable. A target that moves nothing gets weight 0.
//!
//! Everything that depends only on the mesh (areas, sparse weighted targets,
//! the Gram matrix) is built once per session by [`BlendshapeFit::new`]; a
//! frame costs one pass over the targets' nonzero displacements and a small
//! active-set solve ([`solve_box`]).

use nalgebra::{DMatrix, DVector};
use visage_engine::deform::Attachment;
use visage_engine::mesh::Mesh;

/// The ridge weight, relative to each target's squared area-weighted norm.
pub const RIDGE: f64 = 1e-3;

/// A displacement shorter than this fraction of the mesh's bounding-box
/// diagonal counts as zero (exporters leave float noise in targets).
pub const ZERO_FRACTION: f64 = 1e-6;

/// Apple ARKit's 52 blendshape names, in ARKit's documented order.
pub const ARKIT_52: [&str; 52] = [
    "eyeBlinkLeft",
    "eyeLookDownLeft",
    "eyeLookInLeft",
    "eyeLookOutLeft",
    "eyeLookUpLeft",
    "eyeSquintLeft",
    "eyeWideLeft",
    "eyeBlinkRight",
    "eyeLookDownRight",
    "eyeLookInRight",
    "eyeLookOutRight",
    "eyeLookUpRight",
    "eyeSquintRight",
    "eyeWideRight",
    "jawForward",
    "jawLeft",
    "jawRight",
    "jawOpen",
    "mouthClose",
    "mouthFunnel",
    "mouthPucker",
    "mouthLeft",
    "mouthRight",
    "mouthSmileLeft",
    "mouthSmileRight",
    "mouthFrownLeft",
    "mouthFrownRight",
    "mouthDimpleLeft",
    "mouthDimpleRight",
    "mouthStretchLeft",
    "mouthStretchRight",
    "mouthRollLower",
    "mouthRollUpper",
    "mouthShrugLower",
    "mouthShrugUpper",
    "mouthPressLeft",
    "mouthPressRight",
    "mouthLowerDownLeft",
    "mouthLowerDownRight",
    "mouthUpperUpLeft",
    "mouthUpperUpRight",
    "browDownLeft",
    "browDownRight",
    "browInnerUp",
    "browOuterUpLeft",
    "browOuterUpRight",
    "cheekPuff",
    "cheekSquintLeft",
    "cheekSquintRight",
    "noseSneerLeft",
    "noseSneerRight",
    "tongueOut",
];

/// What kind of rig a session's morph targets make.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum RigKind {
    /// Every one of ARKit's 52 names is among the targets.
    Arkit,
    /// Targets with other names.
    Custom,
}

/// The ARKit blendshape a target name stands for, as an index into
/// [`ARKIT_52`]: any case; a prefix up to the last `.`, `:` or `|` dropped
/// (`blendShape1.jawOpen`, `Face:JawOpen`); `_L`/`_R` read as
/// `Left`/`Right` (`eyeBlink_L`); a prefix ending in `_` dropped when the
/// rest is an ARKit name (`ARKit_jawOpen`).
pub(crate) fn arkit_index(name: &str) -> Option<usize> {
    let tail = name.rsplit(['.', ':', '|']).next().unwrap_or(name);
    let mut key = tail.to_ascii_lowercase();
    for (short, long) in [("_l", "left"), ("_r", "right")] {
        if let Some(stem) = key.strip_suffix(short) {
            key = format!("{stem}{long}");
        }
    }
    let find = |k: &str| ARKIT_52.iter().position(|a| a.eq_ignore_ascii_case(k));
    find(&key).or_else(|| {
        key.match_indices('_')
            .find_map(|(i, _)| find(&key[i + 1..]))
    })
}

/// [`RigKind::Arkit`] when all 52 ARKit names are among `names`, else
/// [`RigKind::Custom`].
pub(crate) fn rig_kind(names: &[String]) -> RigKind {
    let mut seen = [false; 52];
    for n in names {
        if let Some(i) = arkit_index(n) {
            seen[i] = true;
        }
    }
    if seen.iter().all(|&s| s) {
        RigKind::Arkit
    } else {
        RigKind::Custom
    }
}

/// One target's nonzero displacements, each times its vertex's area.
#[derive(Debug, Clone)]
struct Column {
    vertices: Vec<u32>,
    weighted: Vec<[f32; 3]>,
}

/// The per-session part of the weight fit (see the module docs).
#[derive(Debug, Clone)]
pub struct BlendshapeFit {
    names: Vec<String>,
    kind: RigKind,
    columns: Vec<Column>,
    /// The vertices some target moves, and their areas.
    support: Vec<(u32, f64)>,
    /// The handles (where the input is measured): their vertices, their
    /// barycentric weights, and each target's motion there (`3 × k`).
    handles: Vec<Handle>,
    /// The weight of a handle's row.
    handle_weight: f64,
    /// `G = ΔᵀAΔ` over the surface, without the ridge (for the residual).
    gram: DMatrix<f64>,
    /// `μ·Σ_h M_hᵀM_h` over every handle's x and y rows.
    handle_xy: DMatrix<f64>,
    /// The same over the z rows.
    handle_z: DMatrix<f64>,
}

/// One handle of the session, as the fit sees it.
#[derive(Debug, Clone)]
struct Handle {
    vertices: [u32; 3],
    weights: [f64; 3],
    /// Per target, its motion at the handle, mesh units.
    motion: Vec<[f64; 3]>,
}

/// The handles together weigh this many times the surface's total area
/// weight: they are where the input is measured, while the rest of the
/// solved surface is the deformation's guess. Chosen on the bench's
/// development expressions (the sweep in the rig table; past 30 the gain is
/// under 10 % while the fit trusts single measured points more).
pub const HANDLE_SHARE: f64 = 30.0;

/// `μ·Σ_h M_hᵀM_h` over the rows `axes` of every handle's target motion.
fn handle_gram(
    handles: &[Handle],
    weight: f64,
    k: usize,
    axes: std::ops::Range<usize>,
) -> DMatrix<f64> {
    let mut g = DMatrix::zeros(k, k);
    for h in handles {
        add_handle(&mut g, h, weight, axes.clone());
    }
    g
}

/// Adds `weight · M_hᵀM_h` over rows `axes` of one handle to `g`.
fn add_handle(g: &mut DMatrix<f64>, h: &Handle, weight: f64, axes: std::ops::Range<usize>) {
    let k = h.motion.len();
    for a in 0..k {
        for b in 0..k {
            let dot: f64 = axes.clone().map(|x| h.motion[a][x] * h.motion[b][x]).sum();
            g[(a, b)] += weight * dot;
        }
    }
}

/// The handle of an attachment: vertices and barycentric weights.
fn handle_of(a: &Attachment, targets: &[visage_engine::mesh::MorphTarget]) -> Option<Handle> {
    let (vertices, weights) = match *a {
        Attachment::Vertex(v) => ([v; 3], [1.0, 0.0, 0.0]),
        Attachment::Triangle { vertices, weights } => (vertices, weights),
    };
    let n = targets.first().map_or(0, |t| t.deltas.len());
    if vertices.iter().any(|&v| v >= n) {
        return None;
    }
    let motion = targets
        .iter()
        .map(|t| {
            let mut m = [0.0; 3];
            for (v, w) in vertices.iter().zip(weights) {
                for (mk, d) in m.iter_mut().zip(t.deltas[*v]) {
                    *mk += w * f64::from(d);
                }
            }
            m
        })
        .collect();
    Some(Handle {
        vertices: vertices.map(|v| v as u32),
        weights,
        motion,
    })
}

/// One frame's weights.
#[derive(Debug, Clone, PartialEq)]
pub struct Weights {
    /// One weight per target, in [0, 1], in the session's target order.
    pub weights: Vec<f32>,
    /// Area-weighted RMS of what the weighted targets leave unexplained,
    /// over the vertices they move, mesh units.
    pub residual_rms: f64,
}

/// Each vertex's area: a third of its triangles', divided by the mean (so
/// weights are dimensionless); 0 for a vertex no triangle uses.
fn vertex_areas(mesh: &Mesh) -> Vec<f64> {
    use visage_engine::geom::{cross, norm, sub};
    let p = &mesh.positions;
    let mut area = vec![0.0; p.len()];
    for t in &mesh.triangles {
        let [a, b, c] = t.map(|i| i as usize);
        let third = norm(cross(sub(p[b], p[a]), sub(p[c], p[a]))) / 6.0;
        for v in [a, b, c] {
            area[v] += third;
        }
    }
    let mean = area.iter().sum::<f64>() / area.len().max(1) as f64;
    if mean > 0.0 {
        area.iter_mut().for_each(|a| *a /= mean);
    }
    area
}

impl BlendshapeFit {
    /// Prepares the fit for `mesh`'s morph targets with the session's
    /// `handles` (where frames are measured; `[]` for a surface-only fit);
    /// `None` when the mesh has no targets.
    pub fn new(mesh: &Mesh, handles: &[Attachment]) -> Option<BlendshapeFit> {
        BlendshapeFit::with_handle_share(mesh, handles, HANDLE_SHARE)
    }

    /// [`BlendshapeFit::new`] with the handles weighing `share` of the
    /// surface (the bench's sweep; 0 fits the surface alone).
    pub fn with_handle_share(
        mesh: &Mesh,
        handles: &[Attachment],
        share: f64,
    ) -> Option<BlendshapeFit> {
        if mesh.morph_targets.is_empty() {
            return None;
        }
        let area = vertex_areas(mesh);
        let zero = (ZERO_FRACTION * mesh.diagonal()) as f32;
        let moves = |d: &[f32; 3]| d.iter().map(|x| x * x).sum::<f32>() > zero * zero;
        let mut moved = vec![false; mesh.positions.len()];
        let columns: Vec<Column> = mesh
            .morph_targets
            .iter()
            .map(|t| {
                let mut c = Column {
                    vertices: Vec::new(),
                    weighted: Vec::new(),
                };
                for (i, d) in t.deltas.iter().enumerate() {
                    if moves(d) && area[i] > 0.0 {
                        moved[i] = true;
                        c.vertices.push(i as u32);
                        c.weighted.push(d.map(|x| (f64::from(x) * area[i]) as f32));
                    }
                }
                c
            })
            .collect();
        let support: Vec<(u32, f64)> = (0..moved.len())
            .filter(|&i| moved[i])
            .map(|i| (i as u32, area[i]))
            .collect();
        let k = columns.len();
        let gram = DMatrix::from_fn(k, k, |a, b| {
            let delta = &mesh.morph_targets[b].deltas;
            let c = &columns[a];
            c.vertices
                .iter()
                .zip(&c.weighted)
                .map(|(&v, w)| {
                    let d = delta[v as usize];
                    (0..3)
                        .map(|x| f64::from(w[x]) * f64::from(d[x]))
                        .sum::<f64>()
                })
                .sum()
        });
        // symmetric up to rounding; make it exactly so
        let gram = (&gram + gram.transpose()) * 0.5;
        let handles: Vec<Handle> = handles
            .iter()
            .filter_map(|a| handle_of(a, &mesh.morph_targets))
            .collect();
        let total: f64 = support.iter().map(|s: &(u32, f64)| s.1).sum();
        let handle_weight = if handles.is_empty() {
            0.0
        } else {
            share * total / handles.len() as f64
        };
        let handle_xy = handle_gram(&handles, handle_weight, k, 0..2);
        let handle_z = handle_gram(&handles, handle_weight, k, 2..3);
        let names: Vec<String> = mesh.morph_targets.iter().map(|t| t.name.clone()).collect();
        Some(BlendshapeFit {
            kind: rig_kind(&names),
            names,
            columns,
            support,
            handles,
            handle_weight,
            gram,
            handle_xy,
            handle_z,
        })
    }

    /// The targets' names, in the order of [`Weights::weights`].
    pub fn names(&self) -> &[String] {
        &self.names
    }

    /// Whether the targets are ARKit's 52.
    pub fn kind(&self) -> RigKind {
        self.kind
    }

    /// Bytes held (the sparse targets and the Gram matrices).
    pub fn bytes(&self) -> usize {
        let k = self.columns.len();
        self.columns
            .iter()
            .map(|c| c.vertices.len() * 16)
            .sum::<usize>()
            + self.support.len() * 16
            + 2 * k * k * 8
    }

    /// [`BlendshapeFit::fit`] with every handle measured in 3D.
    pub fn fit_surface(&self, rest: &[[f64; 3]], positions: &[[f64; 3]]) -> Weights {
        self.fit(rest, positions, &[], true)
    }

    /// The weights that best reproduce `positions` (solved, upload order,
    /// mesh units) from `rest` (the neutral the targets are relative to),
    /// the handles this frame `measured` (per handle; `[]`: all) weighing
    /// as [`HANDLE_SHARE`] says, in depth only when the input had `depth`.
    ///
    /// `positions` and `rest` must have the mesh's vertex count (the
    /// session's outputs always do); missing vertices count as unmoved.
    pub fn fit(
        &self,
        rest: &[[f64; 3]],
        positions: &[[f64; 3]],
        measured: &[bool],
        depth: bool,
    ) -> Weights {
        // the frame's motion once, f32, dense (the columns gather from it)
        let d: Vec<[f32; 3]> = positions
            .iter()
            .zip(rest)
            .map(|(p, r)| [0, 1, 2].map(|k| (p[k] - r[k]) as f32))
            .collect();
        let at = |v: u32| d.get(v as usize).copied().unwrap_or([0.0; 3]);
        let surface: Vec<f64> = self.columns.iter().map(|c| column_dot(c, &d)).collect();
        let mut rhs = surface.clone();
        let mut system = &self.gram + &self.handle_xy;
        if depth {
            system += &self.handle_z;
        }
        let axes = if depth { 0..3 } else { 0..2 };
        for (i, h) in self.handles.iter().enumerate() {
            if !measured.get(i).copied().unwrap_or(true) {
                add_handle(&mut system, h, -self.handle_weight, axes.clone());
                continue;
            }
            let mut dh = [0.0f64; 3];
            for (v, w) in h.vertices.iter().zip(h.weights) {
                for (x, y) in dh.iter_mut().zip(at(*v)) {
                    *x += w * f64::from(y);
                }
            }
            for (r, m) in rhs.iter_mut().zip(&h.motion) {
                *r += self.handle_weight * axes.clone().map(|x| m[x] * dh[x]).sum::<f64>();
            }
        }
        for a in 0..system.nrows() {
            // a target that moves nothing gets weight 0 exactly (its row
            // and right-hand side are zero)
            if system[(a, a)] <= 0.0 {
                system[(a, a)] = 1.0;
            }
            system[(a, a)] *= 1.0 + RIDGE;
        }
        let w = solve_box(&system, &rhs);
        let (mut dd, mut total) = (0.0, 0.0);
        for &(v, a) in &self.support {
            let dv = at(v).map(f64::from);
            dd += a * (dv[0] * dv[0] + dv[1] * dv[1] + dv[2] * dv[2]);
            total += a;
        }
        // the surface's residual alone
        let wv = DVector::from_column_slice(&w);
        let fitted = (&self.gram * &wv).dot(&wv);
        let explained: f64 = w.iter().zip(&surface).map(|(a, b)| a * b).sum();
        let residual = (dd - 2.0 * explained + fitted).max(0.0);
        Weights {
            weights: w.iter().map(|&x| x as f32).collect(),
            residual_rms: if total > 0.0 {
                (residual / total).sqrt()
            } else {
                0.0
            },
        }
    }
}

/// `Σ_i (A_i δ_i) · d_i` over a column's nonzero entries: f32 products in
/// four independent running sums (so the adds pipeline), added in f64.
fn column_dot(c: &Column, d: &[[f32; 3]]) -> f64 {
    let term = |v: u32, w: &[f32; 3]| -> f32 {
        match d.get(v as usize) {
            Some(x) => w[0] * x[0] + w[1] * x[1] + w[2] * x[2],
            None => 0.0,
        }
    };
    let mut acc = [0.0f32; 4];
    let (vs, ws) = (&c.vertices, &c.weighted);
    let chunks = vs.len() / 4;
    for j in 0..chunks {
        let b = 4 * j;
        acc[0] += term(vs[b], &ws[b]);
        acc[1] += term(vs[b + 1], &ws[b + 1]);
        acc[2] += term(vs[b + 2], &ws[b + 2]);
        acc[3] += term(vs[b + 3], &ws[b + 3]);
    }
    for j in 4 * chunks..vs.len() {
        acc[0] += term(vs[j], &ws[j]);
    }
    acc.iter().map(|&a| f64::from(a)).sum()
}

/// `min ½ wᵀGw − bᵀw` subject to `0 ≤ w ≤ 1`, for a symmetric positive
/// definite `G`: a primal active-set method (Stark and Parker's bounded
/// least squares on the normal equations). It starts from the unconstrained
/// minimiser clamped to the box; then the free weights are solved for
/// (Cholesky of their block), a step that would leave the box stops at its
/// edge and binds the weight it reached, and the bound weight with the most
/// negative slope is freed, until none has one. Exact in finitely many
/// steps; capped at `3k + 10` outer steps, always feasible.
pub(crate) fn solve_box(g: &DMatrix<f64>, b: &[f64]) -> Vec<f64> {
    block_pivoting(g, b, 4 * b.len() + 10).unwrap_or_else(|| active_set(g, b))
}

/// The active-set method itself (see [`solve_box`]).
fn active_set(g: &DMatrix<f64>, b: &[f64]) -> Vec<f64> {
    let k = b.len();
    // start from the unconstrained minimiser, clamped: its interior weights
    // free, the rest bound where they were clamped (usually the answer, or
    // a step or two from it)
    let mut free = vec![true; k];
    let mut w = vec![0.0f64; k];
    match solve_free(g, b, &w, &free) {
        Some(z) => {
            for i in 0..k {
                w[i] = z[i].clamp(0.0, 1.0);
                free[i] = z[i] > 0.0 && z[i] < 1.0;
            }
        }
        None => free.iter_mut().for_each(|f| *f = false),
    }
    let scale = b.iter().fold(0.0f64, |m, x| m.max(x.abs()));
    let tol = 1e-12 * (1.0 + scale);
    // a weight freed and bound again at once (a degenerate step) is not
    // picked again until something else changes
    let mut barred: Option<usize> = None;
    let mut freed: Option<usize> = None;
    for _ in 0..(3 * k + 10) {
        if free.iter().any(|&f| f) {
            settle_free(g, b, &mut w, &mut free, freed, &mut barred);
        }
        let grad: Vec<f64> = (0..k)
            .map(|i| (0..k).map(|j| g[(i, j)] * w[j]).sum::<f64>() - b[i])
            .collect();
        let pick = (0..k)
            .filter(|&i| !free[i] && Some(i) != barred)
            .map(|i| (i, if w[i] <= 0.0 { -grad[i] } else { grad[i] }))
            .filter(|&(_, slope)| slope > tol)
            .max_by(|a, c| a.1.total_cmp(&c.1));
        let Some((j, _)) = pick else {
            break;
        };
        free[j] = true;
        freed = Some(j);
        barred = None;
    }
    w.iter_mut().for_each(|x| *x = x.clamp(0.0, 1.0));
    w
}

/// Block principal pivoting (Júdice and Pires) for the box: from the
/// unconstrained minimiser's split into free, at-0 and at-1 weights, solve
/// the free block with the bound ones held, then move every weight that
/// breaks its condition (a free one outside the box, a bound one whose slope
/// points inside) at once; optimal when none does. Usually two or three
/// solves; `None` after `rounds` (then the active-set method decides).
fn block_pivoting(g: &DMatrix<f64>, b: &[f64], rounds: usize) -> Option<Vec<f64>> {
    #[derive(Clone, Copy, PartialEq)]
    enum Side {
        Free,
        Low,
        High,
    }
    let k = b.len();
    let mut side = vec![Side::Free; k];
    let scale = b.iter().fold(0.0f64, |m, x| m.max(x.abs()));
    let tol = 1e-12 * (1.0 + scale);
    // Júdice and Pires' safeguard: while the count of broken conditions
    // does not fall, a few full exchanges are allowed, then only the
    // highest-numbered broken weight moves (Murty's rule, which is finite)
    let (mut best, mut spare) = (k + 1, 3usize);
    for _ in 0..rounds {
        let w: Vec<f64> = side
            .iter()
            .map(|s| if *s == Side::High { 1.0 } else { 0.0 })
            .collect();
        let free: Vec<bool> = side.iter().map(|s| *s == Side::Free).collect();
        let z = solve_free(g, b, &w, &free)?;
        let next: Vec<Side> = (0..k)
            .map(|i| match side[i] {
                Side::Free if z[i] < 0.0 => Side::Low,
                Side::Free if z[i] > 1.0 => Side::High,
                Side::Free => Side::Free,
                bound => {
                    let slope: f64 = (0..k).map(|j| g[(i, j)] * z[j]).sum::<f64>() - b[i];
                    match bound {
                        Side::Low if slope < -tol => Side::Free,
                        Side::High if slope > tol => Side::Free,
                        _ => bound,
                    }
                }
            })
            .collect();
        let broken: Vec<usize> = (0..k).filter(|&i| next[i] != side[i]).collect();
        if broken.is_empty() {
            return Some(z.iter().map(|x| x.clamp(0.0, 1.0)).collect());
        }
        if broken.len() < best {
            best = broken.len();
            spare = 3;
            side = next;
        } else if spare > 0 {
            spare -= 1;
            side = next;
        } else if let Some(&i) = broken.last() {
            side[i] = next[i];
        }
    }
    None
}

/// The inner loop: the free weights moved to their minimiser with the bound
/// ones held, stepping only as far as the box allows and binding each
/// weight that reaches an edge, until the free minimiser is inside.
/// `freed` is the weight just freed (bound again at once, it is `barred`).
fn settle_free(
    g: &DMatrix<f64>,
    b: &[f64],
    w: &mut [f64],
    free: &mut [bool],
    freed: Option<usize>,
    barred: &mut Option<usize>,
) {
    let k = b.len();
    for _ in 0..=k {
        let Some(z) = solve_free(g, b, w, free) else {
            if let Some(j) = freed {
                free[j] = false;
                *barred = Some(j);
            }
            return;
        };
        let (alpha, hit) = step_to_box(w, &z, free);
        let Some(h) = hit else {
            for i in 0..k {
                if free[i] {
                    w[i] = z[i];
                }
            }
            return;
        };
        for i in 0..k {
            if free[i] {
                w[i] += alpha * (z[i] - w[i]);
            }
        }
        w[h] = if z[h] < 0.0 { 0.0 } else { 1.0 };
        free[h] = false;
        if Some(h) == freed && alpha <= 0.0 {
            *barred = Some(h);
        }
        for i in 0..k {
            if free[i] && !(w[i] > 0.0 && w[i] < 1.0) {
                w[i] = w[i].clamp(0.0, 1.0);
                free[i] = false;
            }
        }
    }
}

/// The free weights' unconstrained minimiser with the bound ones held:
/// `G_FF z_F = b_F − G_FB w_B` (bound entries of the result are `w`'s).
fn solve_free(g: &DMatrix<f64>, b: &[f64], w: &[f64], free: &[bool]) -> Option<Vec<f64>> {
    let idx: Vec<usize> = (0..b.len()).filter(|&i| free[i]).collect();
    let m = idx.len();
    let gff = DMatrix::from_fn(m, m, |r, c| g[(idx[r], idx[c])]);
    let rhs = DVector::from_fn(m, |r, _| {
        let i = idx[r];
        b[i] - (0..b.len())
            .filter(|&j| !free[j])
            .map(|j| g[(i, j)] * w[j])
            .sum::<f64>()
    });
    let zf = gff.cholesky()?.solve(&rhs);
    let mut z = w.to_vec();
    for (r, &i) in idx.iter().enumerate() {
        z[i] = zf[r];
    }
    Some(z)
}

/// The largest step `alpha ∈ [0, 1]` from `w` toward `z` that stays in the
/// box, and the free weight that reaches its bound first (`None`: the
/// whole step fits).
fn step_to_box(w: &[f64], z: &[f64], free: &[bool]) -> (f64, Option<usize>) {
    let mut alpha = 1.0f64;
    let mut hit = None;
    for i in 0..w.len() {
        if !free[i] {
            continue;
        }
        let a = if z[i] < 0.0 {
            w[i] / (w[i] - z[i])
        } else if z[i] > 1.0 {
            (1.0 - w[i]) / (z[i] - w[i])
        } else {
            continue;
        };
        if a < alpha || hit.is_none() {
            alpha = a.clamp(0.0, 1.0);
            hit = Some(i);
        }
    }
    (alpha, hit)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use visage_engine::mesh::MorphTarget;

    /// The procedural face with `k` smooth, overlapping analytic targets.
    fn rigged(k: usize) -> (Mesh, Vec<MorphTarget>) {
        let mut mesh = visage_engine::mesh::procedural::procedural_face(900).mesh;
        let targets: Vec<MorphTarget> = (0..k)
            .map(|t| {
                let cx = -4.0 + 8.0 * t as f64 / k.max(2) as f64;
                let deltas = mesh
                    .positions
                    .iter()
                    .map(|p| {
                        let g =
                            (-((p[0] - cx).powi(2) + (p[1] - 1.0 * t as f64).powi(2)) / 8.0).exp();
                        [
                            (0.3 * g * (t as f64 + 1.0).sin()) as f32,
                            (0.4 * g) as f32,
                            (0.2 * g * (t as f64).cos()) as f32,
                        ]
                    })
                    .collect();
                MorphTarget {
                    name: format!("t{t}"),
                    deltas,
                }
            })
            .collect();
        mesh.morph_targets = targets.clone();
        (mesh, targets)
    }

    fn pose(mesh: &Mesh, w: &[f64]) -> Vec<[f64; 3]> {
        mesh.positions
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let mut q = *p;
                for (t, &wt) in mesh.morph_targets.iter().zip(w) {
                    for (qa, d) in q.iter_mut().zip(t.deltas[i]) {
                        *qa += wt * f64::from(d);
                    }
                }
                q
            })
            .collect()
    }

    #[test]
    fn known_weights_come_back() {
        let (mesh, _) = rigged(6);
        let fit = BlendshapeFit::new(&mesh, &[]).unwrap();
        let truth = [0.0, 0.25, 1.0, 0.6, 0.0, 0.9];
        let got = fit.fit_surface(&mesh.positions, &pose(&mesh, &truth));
        for (g, t) in got.weights.iter().zip(truth) {
            assert!(
                (f64::from(*g) - t).abs() < 5e-3,
                "{:?} vs {truth:?}",
                got.weights
            );
        }
        assert!(got.residual_rms < 1e-2, "{}", got.residual_rms);
    }

    #[test]
    fn weights_stay_in_the_box_and_the_residual_shows_what_is_left() {
        let (mesh, _) = rigged(4);
        let fit = BlendshapeFit::new(&mesh, &[]).unwrap();
        // twice a target and minus another: clamped to 1 and 0
        let got = fit.fit_surface(&mesh.positions, &pose(&mesh, &[2.0, -1.0, 0.0, 0.0]));
        assert!(got.weights.iter().all(|w| (0.0..=1.0).contains(w)));
        assert!((got.weights[0] - 1.0).abs() < 1e-3, "{:?}", got.weights);
        assert!(got.residual_rms > 1e-3);
        // the neutral is all zeros
        let rest = fit.fit_surface(&mesh.positions, &mesh.positions);
        assert!(rest.weights.iter().all(|&w| w == 0.0));
        assert_eq!(rest.residual_rms, 0.0);
    }

    #[test]
    fn no_targets_no_fit_and_duplicates_are_solvable() {
        let mesh = visage_engine::mesh::procedural::procedural_face(400).mesh;
        assert!(BlendshapeFit::new(&mesh, &[]).is_none());
        let (mut mesh, t) = rigged(2);
        mesh.morph_targets.push(t[0].clone());
        let fit = BlendshapeFit::new(&mesh, &[]).unwrap();
        let got = fit.fit_surface(&mesh.positions, &pose(&mesh, &[0.8, 0.3, 0.0]));
        // the duplicate shares the weight
        assert!(
            (got.weights[0] + got.weights[2] - 0.8).abs() < 5e-3,
            "{:?}",
            got.weights
        );
    }

    #[test]
    fn arkit_names_in_their_common_spellings() {
        assert_eq!(arkit_index("jawOpen"), Some(17));
        assert_eq!(arkit_index("blendShape1.jawOpen"), Some(17));
        assert_eq!(arkit_index("Face:JAWOPEN"), Some(17));
        assert_eq!(arkit_index("eyeBlink_L"), Some(0));
        assert_eq!(arkit_index("ARKit_mouthSmile_R"), Some(24));
        assert_eq!(arkit_index("smile"), None);
        let mut names: Vec<String> = ARKIT_52.iter().map(|n| format!("bs.{n}")).collect();
        assert_eq!(rig_kind(&names), RigKind::Arkit);
        names.pop();
        assert_eq!(rig_kind(&names), RigKind::Custom);
    }

    /// Brute force over every split of 3 weights into lower, upper and free.
    fn brute(g: &DMatrix<f64>, b: &[f64]) -> f64 {
        let obj = |w: &[f64]| {
            let v = DVector::from_column_slice(w);
            0.5 * (g * &v).dot(&v) - DVector::from_column_slice(b).dot(&v)
        };
        let mut best = f64::INFINITY;
        for code in 0..27 {
            let state: Vec<usize> = (0..3).map(|i| (code / 3usize.pow(i)) % 3).collect();
            let w: Vec<f64> = state
                .iter()
                .map(|&s| if s == 1 { 1.0 } else { 0.0 })
                .collect();
            let free: Vec<bool> = state.iter().map(|&s| s == 2).collect();
            let z = if free.iter().any(|&f| f) {
                match solve_free(g, b, &w, &free) {
                    Some(z) => z,
                    None => continue,
                }
            } else {
                w
            };
            if z.iter().all(|x| (-1e-12..=1.0 + 1e-12).contains(x)) {
                best = best.min(obj(&z));
            }
        }
        best
    }

    proptest! {
        #[test]
        fn the_active_set_finds_the_box_minimum(
            m in proptest::collection::vec(-1.0f64..1.0, 9),
            b in proptest::collection::vec(-2.0f64..2.0, 3),
        ) {
            let a = DMatrix::from_column_slice(3, 3, &m);
            let g = a.transpose() * &a + DMatrix::identity(3, 3) * 0.05;
            let w = solve_box(&g, &b);
            prop_assert!(w.iter().all(|x| (0.0..=1.0).contains(x)));
            let v = DVector::from_column_slice(&w);
            let got = 0.5 * (&g * &v).dot(&v) - DVector::from_column_slice(&b).dot(&v);
            prop_assert!(got <= brute(&g, &b) + 1e-9, "{got} vs {}", brute(&g, &b));
        }
    }
}
