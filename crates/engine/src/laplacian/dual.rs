//! Au et al. 2006 dual Laplacian (spec §2.1–2.3).
//!
//! The dual vertex of face `f` is its centroid `c_f = (v_a+v_b+v_c)/3`
//! (`C = D V`). For an interior face with neighbours `j0, j1, j2` (across
//! edges `(a,b)`, `(b,c)`, `(c,a)`), the dual Laplacian coordinate is
//! `δ̃_f = c_f − Σ_k w_k c_{jk} = h_f ñ_f`, where `w` are the barycentric
//! coordinates of `c_f`'s projection onto the neighbours' plane, `ñ_f` that
//! plane's unit normal (same side as the face normal) and `h_f` the signed
//! distance: "self minus average", pointing outward on convex regions, with
//! no tangential part by construction. One row of `L̃D` has six non-zeros:
//! `+w_k/3` at the vertex of `f` opposite edge `k` and `−w_k/3` at the far
//! vertex of neighbour `k`.
//!
//! Faces with fewer than three neighbours, and faces whose neighbour triangle
//! is degenerate or gives a weight `|w_k| > 10`, are *boundary* rows: in
//! [`BoundaryMode::Fixed`] they use uniform weights over their existing
//! neighbours and keep their rest vector; in [`BoundaryMode::Drop`] they have
//! no row.

use super::topology::FaceAdjacency;
#[cfg(test)]
use crate::geom::normalize_or;
use crate::geom::{cross, dot, norm, scale, sub};
use serde::{Deserialize, Serialize};
use sprs::{CsMat, TriMat};

/// How faces with fewer than three usable neighbours enter the system.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum BoundaryMode {
    /// Uniform weights over the existing neighbours, rest vector kept (the
    /// spec's recommended default: stable, not rotation invariant).
    #[default]
    Fixed,
    /// No row at all (rotation exact, but floppy and ill-conditioned).
    Drop,
}

/// The dual operator of one mesh, with its rest coordinates.
#[derive(Debug, Clone)]
pub struct DualLaplacian {
    /// `#rows × #V` matrix `L̃D`, CSR; one row per face that has one.
    pub rows: CsMat<f64>,
    /// The face each row belongs to.
    pub row_face: Vec<u32>,
    /// Per row: `Some(h_f)` for a rotating interior row, `None` for a
    /// boundary row that keeps its rest vector.
    pub h: Vec<Option<f64>>,
    /// Per row: the rest coordinate `δ̃_f^0` (mesh units).
    pub rest: Vec<[f64; 3]>,
    /// Face adjacency (neighbours across edges).
    pub adjacency: FaceAdjacency,
    /// Rows treated as boundary (fewer than 3 neighbours or guarded).
    pub boundary_rows: usize,
    /// Interior faces demoted to boundary by the weight guard.
    pub guarded_faces: usize,
}

fn centroid(v: &[[f64; 3]], t: [u32; 3]) -> [f64; 3] {
    let [a, b, c] = t.map(|i| v[i as usize]);
    [
        (a[0] + b[0] + c[0]) / 3.0,
        (a[1] + b[1] + c[1]) / 3.0,
        (a[2] + b[2] + c[2]) / 3.0,
    ]
}

/// The barycentric weights of the projection of `c` onto the plane of
/// `p`, the plane's unit normal and the signed height; `None` when the
/// triangle `p` is degenerate (twice its area below `min_area2`).
pub(crate) fn projection_weights(
    c: [f64; 3],
    p: [[f64; 3]; 3],
    min_area2: f64,
) -> Option<([f64; 3], [f64; 3], f64)> {
    let nrm = cross(sub(p[1], p[0]), sub(p[2], p[0]));
    let a2 = norm(nrm);
    if !(a2 > min_area2) {
        return None;
    }
    let n = scale(nrm, 1.0 / a2);
    let h = dot(sub(c, p[0]), n);
    let q = sub(c, scale(n, h));
    let w0 = dot(cross(sub(p[1], q), sub(p[2], q)), n) / a2;
    let w1 = dot(cross(sub(p[2], q), sub(p[0], q)), n) / a2;
    Some(([w0, w1, 1.0 - w0 - w1], n, h))
}

impl DualLaplacian {
    /// Builds `L̃D` for `positions` (ideally centred, see spec conventions).
    pub fn new(
        positions: &[[f64; 3]],
        triangles: &[[u32; 3]],
        mode: BoundaryMode,
    ) -> DualLaplacian {
        let n = positions.len();
        let adjacency = FaceAdjacency::new(triangles);
        let cents: Vec<[f64; 3]> = triangles.iter().map(|&t| centroid(positions, t)).collect();
        let mean_edge = {
            let s: f64 = triangles
                .iter()
                .map(|t| norm(sub(positions[t[1] as usize], positions[t[0] as usize])))
                .sum();
            s / triangles.len().max(1) as f64
        };
        let min_area2 = 1e-6 * mean_edge * mean_edge;
        let mut entries: Vec<(usize, usize, f64)> = Vec::with_capacity(triangles.len() * 6);
        let (mut row_face, mut h, mut rest) = (Vec::new(), Vec::new(), Vec::new());
        let (mut boundary_rows, mut guarded) = (0, 0);
        for (f, t) in triangles.iter().enumerate() {
            let nb = adjacency.nbr[f];
            let r = row_face.len();
            if nb.iter().all(|&j| j != FaceAdjacency::NONE) {
                let p = nb.map(|j| cents[j as usize]);
                if let Some((w, _, hf)) = projection_weights(cents[f], p, min_area2)
                    && w.iter().all(|x| x.abs() <= 10.0)
                {
                    // closed form: +w_k/3 at p_k, −w_k/3 at o_k
                    let pk = [t[2], t[0], t[1]];
                    for k in 0..3 {
                        let e = (t[k], t[(k + 1) % 3]);
                        let other = triangles[nb[k] as usize];
                        let o = other
                            .iter()
                            .copied()
                            .find(|&v| v != e.0 && v != e.1)
                            .unwrap_or(other[0]);
                        entries.push((r, pk[k] as usize, w[k] / 3.0));
                        entries.push((r, o as usize, -w[k] / 3.0));
                    }
                    let delta = sub(
                        cents[f],
                        [0, 1, 2]
                            .iter()
                            .fold([0.0; 3], |acc, &k| crate::geom::add(acc, scale(p[k], w[k]))),
                    );
                    row_face.push(f as u32);
                    h.push(Some(hf));
                    rest.push(delta);
                    continue;
                }
                guarded += 1;
            }
            // boundary row
            if mode == BoundaryMode::Drop {
                continue;
            }
            let present: Vec<u32> = nb
                .iter()
                .copied()
                .filter(|&j| j != FaceAdjacency::NONE)
                .collect();
            if present.is_empty() {
                continue;
            }
            let k = present.len() as f64;
            for &v in t {
                entries.push((r, v as usize, 1.0 / 3.0));
            }
            let mut avg = [0.0; 3];
            for &j in &present {
                for &v in &triangles[j as usize] {
                    entries.push((r, v as usize, -1.0 / (3.0 * k)));
                }
                avg = crate::geom::add(avg, scale(cents[j as usize], 1.0 / k));
            }
            row_face.push(f as u32);
            h.push(None);
            rest.push(sub(cents[f], avg));
            boundary_rows += 1;
        }
        let rows_n = row_face.len();
        let mut tri = TriMat::with_capacity((rows_n, n), entries.len());
        for (r, c, v) in entries {
            tri.add_triplet(r, c, v);
        }
        DualLaplacian {
            rows: tri.to_csr(),
            row_face,
            h,
            rest,
            adjacency,
            boundary_rows,
            guarded_faces: guarded,
        }
    }

    /// Step 2 of the iteration: re-orients every rotating row's coordinate
    /// along the current neighbour-plane normal, keeping its length `|h_f|`;
    /// boundary rows keep their rest vector. `centroids` is scratch of
    /// `#F` entries.
    pub(crate) fn update_targets(
        &self,
        v: &[[f64; 3]],
        triangles: &[[u32; 3]],
        centroids: &mut Vec<[f64; 3]>,
        out: &mut [[f64; 3]],
    ) {
        // Face sums stand in for centroids: the plane normal's direction is
        // scale invariant.
        face_sums(v, triangles, centroids);
        for (r, (&f, hf)) in self.row_face.iter().zip(&self.h).enumerate() {
            out[r] = match hf {
                Some(hf) => {
                    let nb = self.adjacency.nbr[f as usize];
                    let p0 = centroids[nb[0] as usize];
                    let n = cross(
                        sub(centroids[nb[1] as usize], p0),
                        sub(centroids[nb[2] as usize], p0),
                    );
                    let l = norm(n);
                    if l > 0.0 && l.is_finite() {
                        scale(n, hf / l)
                    } else {
                        self.rest[r]
                    }
                }
                None => self.rest[r],
            };
        }
    }
}

/// Each face's vertex sum (three times its centroid) into `out`: what the
/// rotating rows' plane normals are taken over (their direction is scale
/// invariant).
pub(crate) fn face_sums(v: &[[f64; 3]], triangles: &[[u32; 3]], out: &mut Vec<[f64; 3]>) {
    out.clear();
    out.extend(triangles.iter().map(|t| {
        let (a, b, c) = (v[t[0] as usize], v[t[1] as usize], v[t[2] as usize]);
        [a[0] + b[0] + c[0], a[1] + b[1] + c[1], a[2] + b[2] + c[2]]
    }));
}

/// Is the mesh vertex-3-colourable with every triangle using three colours?
/// Then `D` has a 2-dimensional null space per component (spec §2.1) and
/// the regulariser must be on.
pub fn three_colourable(n: usize, triangles: &[[u32; 3]], adjacency: &FaceAdjacency) -> bool {
    let mut colour = vec![u8::MAX; n];
    let mut done = vec![false; triangles.len()];
    let mut queue = std::collections::VecDeque::new();
    for start in 0..triangles.len() {
        if done[start] {
            continue;
        }
        let t = triangles[start];
        for (k, &v) in t.iter().enumerate() {
            if colour[v as usize] == u8::MAX {
                colour[v as usize] = k as u8;
            }
        }
        queue.push_back(start);
        done[start] = true;
        while let Some(f) = queue.pop_front() {
            let t = triangles[f];
            let c = t.map(|v| colour[v as usize]);
            if c.contains(&u8::MAX) || c[0] == c[1] || c[1] == c[2] || c[0] == c[2] {
                return false;
            }
            for &j in &adjacency.nbr[f] {
                if j == FaceAdjacency::NONE || done[j as usize] {
                    continue;
                }
                let g = triangles[j as usize];
                for &v in &g {
                    if colour[v as usize] == u8::MAX {
                        let used: Vec<u8> = g
                            .iter()
                            .map(|&u| colour[u as usize])
                            .filter(|&x| x != u8::MAX)
                            .collect();
                        colour[v as usize] = (0..3u8).find(|x| !used.contains(x)).unwrap_or(0);
                    }
                }
                done[j as usize] = true;
                queue.push_back(j as usize);
            }
        }
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::laplacian::cotan::apply;
    use crate::laplacian::fixtures::{icosphere, planar_grid};

    #[test]
    fn d1_weights_sum_to_one_and_coordinate_is_normal() {
        let m = icosphere(2, 1.0);
        let d = DualLaplacian::new(&m.positions, &m.triangles, BoundaryMode::Fixed);
        let rows = apply(&d.rows, &m.positions);
        for (r, row) in d.rows.outer_iterator().enumerate() {
            let s: f64 = row.iter().map(|(_, &w)| w).sum();
            assert!(s.abs() < 1e-12, "row sum {s}");
            // δ̃ equals the stored rest vector and is along ñ (cross = 0)
            assert!(norm(sub(rows[r], d.rest[r])) < 1e-12);
            let f = d.row_face[r] as usize;
            let nb = d.adjacency.nbr[f];
            let cents: Vec<_> = nb
                .iter()
                .map(|&j| centroid(&m.positions, m.triangles[j as usize]))
                .collect();
            let n = normalize_or(
                cross(sub(cents[1], cents[0]), sub(cents[2], cents[0])),
                [0.0; 3],
            );
            assert!(norm(cross(rows[r], n)) < 1e-14);
        }
    }

    #[test]
    fn d2_planar_interior_heights_vanish() {
        let m = planar_grid(15, 15, 0.6, 5);
        let d = DualLaplacian::new(&m.positions, &m.triangles, BoundaryMode::Fixed);
        for h in d.h.iter().flatten() {
            assert!(h.abs() < 1e-15);
        }
    }

    #[test]
    fn d3_sphere_heights_outward_one_sixth() {
        let r = 3.0;
        let m = icosphere(4, r);
        let d = DualLaplacian::new(&m.positions, &m.triangles, BoundaryMode::Fixed);
        for (row, h) in d.h.iter().enumerate() {
            let h = h.unwrap();
            assert!(h > 0.0);
            let t = m.triangles[d.row_face[row] as usize];
            let l2 = t
                .iter()
                .map(|&i| {
                    t.iter()
                        .map(|&j| {
                            dot(
                                sub(m.positions[i as usize], m.positions[j as usize]),
                                sub(m.positions[i as usize], m.positions[j as usize]),
                            )
                        })
                        .sum::<f64>()
                })
                .sum::<f64>()
                / 6.0;
            let ratio = h * r / l2;
            assert!(
                (ratio - 1.0 / 6.0).abs() < 0.02 / 6.0 * 3.0,
                "ratio {ratio}"
            );
        }
    }

    #[test]
    fn d4_three_colourability_detector() {
        // uniform diagonals: colourable
        let mut m = planar_grid(8, 8, 0.0, 1);
        let nx = 8u32;
        m.triangles.clear();
        for j in 0..7u32 {
            for i in 0..7u32 {
                let a = j * nx + i;
                m.triangles.push([a, a + 1, a + nx + 1]);
                m.triangles.push([a, a + nx + 1, a + nx]);
            }
        }
        let adj = FaceAdjacency::new(&m.triangles);
        assert!(three_colourable(m.positions.len(), &m.triangles, &adj));
        let s = icosphere(2, 1.0);
        let adj = FaceAdjacency::new(&s.triangles);
        assert!(!three_colourable(s.positions.len(), &s.triangles, &adj));
    }

    #[test]
    fn d5_closed_form_equals_centroid_difference() {
        let mut m = icosphere(2, 1.0);
        let mut rng = crate::laplacian::fixtures::Rng(99);
        for p in &mut m.positions {
            for x in p.iter_mut() {
                *x += (rng.next() - 0.5) * 0.05;
            }
        }
        let d = DualLaplacian::new(&m.positions, &m.triangles, BoundaryMode::Fixed);
        let rows = apply(&d.rows, &m.positions);
        for (r, row) in rows.iter().enumerate() {
            let rel = norm(sub(*row, d.rest[r])) / norm(d.rest[r]).max(1e-30);
            assert!(rel < 1e-10, "row {r}: {rel}");
        }
    }

    #[test]
    fn d6_update_keeps_lengths() {
        let m = icosphere(2, 1.0);
        let d = DualLaplacian::new(&m.positions, &m.triangles, BoundaryMode::Fixed);
        let moved: Vec<_> = m
            .positions
            .iter()
            .map(|p| [p[0] * 1.3, p[1] + 0.2 * p[0] * p[0], p[2]])
            .collect();
        let mut scratch = Vec::new();
        let mut out = vec![[0.0; 3]; d.rest.len()];
        d.update_targets(&moved, &m.triangles, &mut scratch, &mut out);
        for (r, o) in out.iter().enumerate() {
            let h = d.h[r].unwrap().abs();
            assert!((norm(*o) - h).abs() <= 1e-14 * h.max(1e-300) + 1e-300);
        }
    }
}
