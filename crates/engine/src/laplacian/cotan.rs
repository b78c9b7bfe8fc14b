//! Cotangent Laplacian with mixed Voronoi areas (spec §1).
//!
//! `L_c` is the symmetric, negative semi-definite stiffness matrix with
//! `(L_c)_ij = ½(cot α_ij + cot β_ij)` on edges (one angle on a boundary
//! edge) and `−Σ_j w_ij` on the diagonal, so `(L_c V)_i = Σ_j w_ij (v_j − v_i)`
//! in length units. The Laplacian coordinate is `l_i = (L_c V)_i / A_i` with
//! the mixed area `A_i` (Meyer et al. 2003); it approximates `−2H n`.
//! Cotangents are computed without trigonometry as `(a·b)/‖a×b‖`. No
//! clamping by default (clamping breaks linear precision); degenerate
//! triangles (`‖a×b‖ ≤ 1e-12·ℓ_max²`) contribute nothing and are counted.

use crate::geom::{cross, dot, norm, sub};
use sprs::{CsMat, TriMat};

/// The operator and its areas.
#[derive(Debug, Clone)]
pub struct CotanLaplacian {
    /// `#V×#V` stiffness matrix `L_c`, CSR, length units.
    pub matrix: CsMat<f64>,
    /// Mixed Voronoi area `A_i` per vertex, squared mesh units.
    pub areas: Vec<f64>,
    /// Triangles skipped as degenerate.
    pub degenerate_triangles: usize,
    /// Edges with a negative weight (non-Delaunay), a quality warning only.
    pub negative_weights: usize,
}

/// Builds `L_c` and the mixed areas. `clamp` limits each cotangent to
/// `[−clamp, clamp]` when given (spec: 19.1, i.e. 3°, for bad meshes).
pub fn cotan_laplacian(
    positions: &[[f64; 3]],
    triangles: &[[u32; 3]],
    clamp: Option<f64>,
) -> CotanLaplacian {
    let n = positions.len();
    let mut tri = TriMat::with_capacity((n, n), triangles.len() * 12);
    let mut areas = vec![0.0f64; n];
    let mut diag = vec![0.0f64; n];
    let mut degenerate = 0;
    // accumulate per-edge weights for the negative count
    let mut edge_w: Vec<(u32, u32, f64)> = Vec::with_capacity(triangles.len() * 3);
    for t in triangles {
        let v = t.map(|i| positions[i as usize]);
        if super::is_degenerate(v) {
            degenerate += 1;
            continue;
        }
        let dbl_area = norm(cross(sub(v[1], v[0]), sub(v[2], v[0])));
        let mut cot = [0.0; 3];
        for k in 0..3 {
            // angle at corner k between edges to the other two corners
            let a = sub(v[(k + 1) % 3], v[k]);
            let b = sub(v[(k + 2) % 3], v[k]);
            let mut c = dot(a, b) / dbl_area;
            if let Some(cl) = clamp {
                c = c.clamp(-cl, cl);
            }
            cot[k] = c;
        }
        for k in 0..3 {
            let (i, j) = (t[(k + 1) % 3] as usize, t[(k + 2) % 3] as usize);
            let w = 0.5 * cot[k];
            tri.add_triplet(i, j, w);
            tri.add_triplet(j, i, w);
            diag[i] -= w;
            diag[j] -= w;
            edge_w.push(((i.min(j)) as u32, (i.max(j)) as u32, w));
        }
        // mixed area
        let area = 0.5 * dbl_area;
        let obtuse =
            (0..3).find(|&k| dot(sub(v[(k + 1) % 3], v[k]), sub(v[(k + 2) % 3], v[k])) < 0.0);
        for k in 0..3 {
            let i = t[k] as usize;
            areas[i] += match obtuse {
                None => {
                    // Voronoi part: (1/8)(|v_i − v_j|² cot θ_k' + |v_i − v_k'|² cot θ_j)
                    let j = (k + 1) % 3;
                    let l = (k + 2) % 3;
                    let lij2 = dot(sub(v[k], v[j]), sub(v[k], v[j]));
                    let lil2 = dot(sub(v[k], v[l]), sub(v[k], v[l]));
                    (lij2 * cot[l] + lil2 * cot[j]) / 8.0
                }
                Some(o) if o == k => area / 2.0,
                Some(_) => area / 4.0,
            };
        }
    }
    for (i, d) in diag.iter().enumerate() {
        tri.add_triplet(i, i, *d);
    }
    edge_w.sort_unstable_by_key(|e| (e.0, e.1));
    let mut negative = 0;
    let mut k = 0;
    while k < edge_w.len() {
        let mut s = 0.0;
        let mut m = k;
        while m < edge_w.len() && edge_w[m].0 == edge_w[k].0 && edge_w[m].1 == edge_w[k].1 {
            s += edge_w[m].2;
            m += 1;
        }
        if s < 0.0 {
            negative += 1;
        }
        k = m;
    }
    CotanLaplacian {
        matrix: tri.to_csr(),
        areas,
        degenerate_triangles: degenerate,
        negative_weights: negative,
    }
}

/// `L·X` for a CSR matrix and `#V×3` points.
pub fn apply(l: &CsMat<f64>, x: &[[f64; 3]]) -> Vec<[f64; 3]> {
    let mut out = vec![[0.0; 3]; l.rows()];
    for (r, row) in l.outer_iterator().enumerate() {
        let mut acc = [0.0; 3];
        for (c, &w) in row.iter() {
            for k in 0..3 {
                acc[k] += w * x[c][k];
            }
        }
        out[r] = acc;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::laplacian::fixtures::{icosphere, planar_grid};
    use crate::laplacian::topology::FaceAdjacency;

    fn interior(n: usize, tris: &[[u32; 3]]) -> Vec<bool> {
        let adj = FaceAdjacency::new(tris);
        let mut inner = vec![true; n];
        for (f, t) in tris.iter().enumerate() {
            for k in 0..3 {
                if adj.nbr[f][k] == FaceAdjacency::NONE {
                    inner[t[k] as usize] = false;
                    inner[t[(k + 1) % 3] as usize] = false;
                }
            }
        }
        inner
    }

    #[test]
    fn c1_symmetric_rows_sum_to_zero() {
        let m = planar_grid(12, 10, 0.6, 7);
        let l = cotan_laplacian(&m.positions, &m.triangles, None);
        let t = l.matrix.transpose_view().to_csr();
        let maxw = l.matrix.data().iter().fold(0.0f64, |a, &b| a.max(b.abs()));
        for (r, row) in l.matrix.outer_iterator().enumerate() {
            let s: f64 = row.iter().map(|(_, &w)| w).sum();
            assert!(s.abs() <= 1e-12 * maxw, "row {r} sums to {s}");
            for (c, &w) in row.iter() {
                assert_eq!(Some(&w), t.get(r, c));
            }
        }
    }

    #[test]
    fn c2_c3_c4_planar_and_linear_precision() {
        let m = planar_grid(20, 20, 0.4, 11);
        let inner = interior(m.positions.len(), &m.triangles);
        // rotate and translate the plane in 3D (C4)
        let (ca, sa) = (0.3f64.cos(), 0.3f64.sin());
        let moved: Vec<[f64; 3]> = m
            .positions
            .iter()
            .map(|p| {
                [
                    ca * p[0] + 5.0,
                    sa * p[0] * 0.6 + p[1] * 0.8 - 2.0,
                    sa * p[0] * 0.8 - p[1] * 0.6 + 1.0,
                ]
            })
            .collect();
        for pos in [&m.positions, &moved] {
            let l = cotan_laplacian(pos, &m.triangles, None);
            let lv = apply(&l.matrix, pos);
            let f: Vec<[f64; 3]> = m
                .positions
                .iter()
                .map(|p| [3.0 * p[0] - 2.0 * p[1] + 1.0, 1.0, 0.0])
                .collect();
            let lf = apply(&l.matrix, &f);
            for i in (0..pos.len()).filter(|&i| inner[i]) {
                assert!(norm(lv[i]) < 1e-12 * 10.0, "vertex {i}: {:?}", lv[i]);
                assert!(lf[i][0].abs() < 1e-12 * 10.0 && lf[i][1].abs() < 1e-12);
            }
        }
    }

    #[test]
    fn c5_areas_sum_to_surface_area() {
        for m in [planar_grid(9, 13, 0.9, 3), icosphere(2, 1.7)] {
            let l = cotan_laplacian(&m.positions, &m.triangles, None);
            let total: f64 = m
                .triangles
                .iter()
                .map(|t| {
                    let v = t.map(|i| m.positions[i as usize]);
                    0.5 * norm(cross(sub(v[1], v[0]), sub(v[2], v[0])))
                })
                .sum();
            let s: f64 = l.areas.iter().sum();
            assert!((s - total).abs() <= 1e-12 * total);
        }
    }

    #[test]
    fn c6_c7_sphere_curvature() {
        let r = 2.5;
        let m = icosphere(3, r);
        let l = cotan_laplacian(&m.positions, &m.triangles, None);
        let lv = apply(&l.matrix, &m.positions);
        let mut sum = [0.0; 3];
        for (i, x) in lv.iter().enumerate() {
            for k in 0..3 {
                sum[k] += x[k];
            }
            let li = crate::geom::scale(*x, 1.0 / l.areas[i]);
            let ratio = norm(li) * r / 2.0;
            assert!((0.999..=1.001).contains(&ratio), "ratio {ratio}");
            let nrm = crate::geom::scale(m.positions[i], 1.0 / r);
            assert!(-dot(li, nrm) / norm(li) > 0.9999);
        }
        assert!(norm(sum) < 1e-12 * r);
    }

    #[test]
    fn c9_degenerate_triangle_gives_no_nan() {
        let positions = vec![[0., 0., 0.], [1., 0., 0.], [2., 0., 0.], [1., 1., 0.]];
        let tris = vec![[0, 1, 2], [0, 2, 3]];
        let l = cotan_laplacian(&positions, &tris, None);
        assert_eq!(l.degenerate_triangles, 1);
        assert!(l.matrix.data().iter().all(|x| x.is_finite()));
        assert!(l.areas.iter().all(|x| x.is_finite()));
    }
}
