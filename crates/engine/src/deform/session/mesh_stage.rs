//! A session's first two build stages: the weld (seam copies merged, handles and anchors
//! resolved on the welded mesh) and the solve mesh (the components holding a handle, centred).
//! Positions are mesh units.

use super::Handle;
use crate::deform::{Attachment, ConstraintKind, DeformError, DeformOptions};
use crate::geom::{norm, scale, sub};
use crate::index::{SolveVertex, WeldedVertex};
use crate::laplacian::topology::vertex_components;
use crate::mesh::Mesh;
use crate::mesh::weld::Weld;
use std::collections::HashMap;

/// A handle on the welded mesh: up to three vertices and their weights.
type WeldedHandle = ([WeldedVertex; 3], [f64; 3]);

/// Stage 1, weld: the welded mesh, and the handles and anchors on it.
pub(super) struct Welded {
    pub(super) weld: Weld,
    /// Per handle: welded vertices and barycentric weights.
    pub(super) handles: Vec<WeldedHandle>,
    pub(super) anchors: Vec<WeldedVertex>,
}

/// Stage 2, components: the solve mesh (components holding a handle),
/// centred.
pub(super) struct SolveMesh {
    pub(super) v0: Vec<[f64; 3]>,
    pub(super) centre: [f64; 3],
    pub(super) diagonal: f64,
    pub(super) triangles: Vec<[u32; 3]>,
    pub(super) solve_of_upload: Vec<Option<SolveVertex>>,
    pub(super) seam_offset: Vec<[f32; 3]>,
    pub(super) handles: Vec<Handle>,
    pub(super) anchors: Vec<SolveVertex>,
    pub(super) components: usize,
    pub(super) held: Vec<usize>,
}

/// The welded vertex of upload vertex `index`, named `field[position]` in
/// errors.
fn weld_of(
    weld: &Weld,
    field: &'static str,
    position: usize,
    index: usize,
) -> Result<WeldedVertex, DeformError> {
    let n_up = weld.of_upload.len();
    if index >= n_up {
        return Err(DeformError::IndexOutOfRange {
            field,
            position,
            index: index as u64,
            vertex_count: n_up,
        });
    }
    weld.of_upload[index].ok_or(DeformError::Unreferenced {
        field,
        position,
        index,
    })
}

/// One handle on the welded mesh, and its upload vertex when it is one
/// vertex (a vertex attachment, or any attachment in hard mode, snapped to
/// its heaviest corner).
fn resolve_attachment(
    weld: &Weld,
    field: &'static str,
    position: usize,
    a: &Attachment,
    hard: bool,
) -> Result<(WeldedHandle, Option<usize>), DeformError> {
    match *a {
        Attachment::Vertex(v) => {
            let w = weld_of(weld, field, position, v)?;
            Ok((([w; 3], [1.0, 0.0, 0.0]), Some(v)))
        }
        Attachment::Triangle { vertices, weights } => {
            let sum: f64 = weights.iter().sum();
            if weights.iter().any(|w| !(w.is_finite() && *w >= -1e-9))
                || !((sum - 1.0).abs() < 1e-6)
            {
                return Err(DeformError::BadWeights { field, position });
            }
            let mut ws = [WeldedVertex::new(0); 3];
            for k in 0..3 {
                ws[k] = weld_of(weld, field, position, vertices[k])?;
            }
            let weights = weights.map(|w| w.max(0.0) / sum);
            if hard {
                let k = (0..3)
                    .max_by(|&a, &b| weights[a].total_cmp(&weights[b]))
                    .unwrap_or(0);
                Ok((([ws[k]; 3], [1.0, 0.0, 0.0]), Some(vertices[k])))
            } else {
                Ok(((ws, weights), None))
            }
        }
    }
}

/// Stage 1: welds the mesh and resolves handles and anchors on it. Vertex
/// handles must be distinct where they are unknowns removed (hard mode) or
/// where the caller named vertices (`features`); anchors must be distinct
/// from them and from each other.
pub(super) fn weld(
    mesh: &Mesh,
    field: &'static str,
    attachments: &[Attachment],
    anchors: &[usize],
    options: &DeformOptions,
) -> Result<Welded, DeformError> {
    let diag_up = mesh.diagonal().max(f64::MIN_POSITIVE);
    let weld = Weld::new(mesh, options.weld_tolerance * diag_up);
    let hard = options.constraints == ConstraintKind::Hard;
    let resolved = attachments
        .iter()
        .enumerate()
        .map(|(position, a)| resolve_attachment(&weld, field, position, a, hard))
        .collect::<Result<Vec<_>, _>>()?;
    let mut seen: HashMap<WeldedVertex, (usize, usize)> = HashMap::new();
    for (position, (h, vertex)) in resolved.iter().enumerate() {
        let Some(index) = *vertex else { continue };
        if !hard && field != "features" {
            continue;
        }
        if let Some(&(first, a)) = seen.get(&h.0[0]) {
            return Err(DeformError::Duplicate {
                field,
                first,
                second: position,
                a,
                b: index,
            });
        }
        seen.insert(h.0[0], (position, index));
    }
    let handles: Vec<_> = resolved.into_iter().map(|(h, _)| h).collect();
    let mut anchor_w = Vec::with_capacity(anchors.len());
    let mut seen_a = HashMap::new();
    for (position, &index) in anchors.iter().enumerate() {
        let w = weld_of(&weld, "anchors", position, index)?;
        if let Some(&(first, a)) = seen.get(&w).or_else(|| seen_a.get(&w)) {
            return Err(DeformError::Duplicate {
                field: "anchors",
                first,
                second: position,
                a,
                b: index,
            });
        }
        seen_a.insert(w, (position, index));
        anchor_w.push(w);
    }
    Ok(Welded {
        weld,
        handles,
        anchors: anchor_w,
    })
}

/// Per welded component: whether a handle touches it, and the sizes of the
/// components held at rest.
fn active_components(welded: &Welded) -> (Vec<u32>, Vec<bool>, Vec<usize>) {
    let weld = &welded.weld;
    let (comp, ncomp) = vertex_components(weld.positions.len(), &weld.triangles);
    let mut active = vec![false; ncomp];
    for (hw, ww) in &welded.handles {
        for k in 0..3 {
            if ww[k] > 0.0 {
                active[comp[hw[k].get()] as usize] = true;
            }
        }
    }
    let mut comp_size = vec![0usize; ncomp];
    for &c in &comp {
        comp_size[c as usize] += 1;
    }
    let held: Vec<usize> = (0..ncomp)
        .filter(|&c| !active[c])
        .map(|c| comp_size[c])
        .collect();
    (comp, active, held)
}

/// The centroid of `points` (the origin for none).
fn centroid(points: &[[f64; 3]]) -> [f64; 3] {
    let mut c = [0.0; 3];
    for p in points {
        for k in 0..3 {
            c[k] += p[k];
        }
    }
    scale(c, 1.0 / points.len().max(1) as f64)
}

/// Stage 2: components with a handle are solved, the rest stay at rest;
/// the solve mesh is numbered densely and centred.
pub(super) fn solve_mesh(mesh: &Mesh, welded: &Welded) -> SolveMesh {
    let weld = &welded.weld;
    let nw = weld.positions.len();
    let (comp, active, held) = active_components(welded);
    let mut solve_of_weld: Vec<Option<SolveVertex>> = vec![None; nw];
    let mut solve_pos = Vec::new();
    for w in 0..nw {
        if active[comp[w] as usize] {
            solve_of_weld[w] = Some(SolveVertex::new(solve_pos.len()));
            solve_pos.push(weld.positions[w]);
        }
    }
    let triangles: Vec<[u32; 3]> = weld
        .triangles
        .iter()
        .filter(|t| active[comp[t[0] as usize] as usize])
        .filter_map(|t| {
            let s = [0, 1, 2].map(|k| solve_of_weld[t[k] as usize]);
            Some([s[0]?.raw(), s[1]?.raw(), s[2]?.raw()])
        })
        .collect();
    let (lo, hi) = crate::mesh::bounds(&solve_pos);
    let diagonal = norm(sub(hi, lo)).max(f64::MIN_POSITIVE);
    let centre = centroid(&solve_pos);
    let v0: Vec<[f64; 3]> = solve_pos.iter().map(|p| sub(*p, centre)).collect();
    let n_up = mesh.positions.len();
    let mut solve_of_upload = vec![None; n_up];
    let mut seam_offset = vec![[0.0f32; 3]; n_up];
    for i in 0..n_up {
        let Some(w) = weld.of_upload[i] else { continue };
        if let Some(s) = solve_of_weld[w.get()] {
            solve_of_upload[i] = Some(s);
            let rep = weld.positions[w.get()];
            seam_offset[i] = sub(mesh.positions[i], rep).map(|x| x as f32);
        }
    }
    // a triangle's corners share its component, so all are solved
    let handles: Vec<Handle> = welded
        .handles
        .iter()
        .map(|(hw, ww)| Handle {
            v: hw.map(|w| solve_of_weld[w.get()].unwrap_or(SolveVertex::new(0))),
            w: *ww,
        })
        .collect();
    let anchors: Vec<SolveVertex> = welded
        .anchors
        .iter()
        .filter_map(|&w| solve_of_weld[w.get()])
        .collect();
    SolveMesh {
        v0,
        centre,
        diagonal,
        triangles,
        solve_of_upload,
        seam_offset,
        handles,
        anchors,
        components: active.len(),
        held,
    }
}
