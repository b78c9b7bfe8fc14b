//! Discrete Laplace operators on triangle meshes.
//!
//! * [`cotan`]: the cotangent ("stiffness") matrix `L_c` with mixed Voronoi
//!   areas (Meyer et al. 2003), the primal operator of Zhao & Tai Eq. 1.
//! * [`dual`]: Au et al. 2006's dual Laplacian `L̃D` on face centroids, the
//!   main deformation operator.
//! * [`uniform_rows`]: the graph Laplacian used as a displacement regulariser.
//!
//! All matrices are `#V` wide and act on x, y and z columns independently;
//! the paper's `3n×3n` block matrix is never built. Sparse matrices are
//! `sprs` CSR (rows are equations).

pub mod cotan;
pub mod dual;
pub mod topology;

use sprs::{CsMat, TriMat};

/// Is the triangle degenerate (twice its area `≤ 1e-12·ℓ_max²`, or not
/// finite)? Such triangles contribute nothing to the operators.
pub(crate) fn is_degenerate(v: [[f64; 3]; 3]) -> bool {
    use crate::geom::{cross, dot, norm, sub};
    let e = [sub(v[2], v[1]), sub(v[0], v[2]), sub(v[1], v[0])];
    let lmax2 = e.iter().map(|x| dot(*x, *x)).fold(0.0, f64::max);
    let dbl_area = norm(cross(e[0], e[1]));
    !(dbl_area > 1e-12 * lmax2) || !dbl_area.is_finite()
}

/// The uniform graph Laplacian `L_u`: `+1` per edge neighbour, `−deg` on the
/// diagonal. Symmetric, negative semi-definite, rows sum to 0.
pub(crate) fn uniform_rows(n: usize, triangles: &[[u32; 3]]) -> CsMat<f64> {
    let mut edges: Vec<(u32, u32)> = Vec::with_capacity(triangles.len() * 3);
    for t in triangles {
        for k in 0..3 {
            let (a, b) = (t[k], t[(k + 1) % 3]);
            edges.push((a.min(b), a.max(b)));
        }
    }
    edges.sort_unstable();
    edges.dedup();
    let mut tri = TriMat::with_capacity((n, n), edges.len() * 4);
    let mut deg = vec![0.0f64; n];
    for &(a, b) in &edges {
        tri.add_triplet(a as usize, b as usize, 1.0);
        tri.add_triplet(b as usize, a as usize, 1.0);
        deg[a as usize] += 1.0;
        deg[b as usize] += 1.0;
    }
    for (i, d) in deg.iter().enumerate() {
        tri.add_triplet(i, i, -d);
    }
    tri.to_csr()
}

#[cfg(test)]
pub(crate) mod fixtures {
    //! Procedural test meshes.
    use crate::mesh::Mesh;

    /// A deterministic xorshift generator for fixtures.
    pub(crate) struct Rng(pub u64);
    impl Rng {
        /// Uniform in [0, 1).
        pub(crate) fn next(&mut self) -> f64 {
            self.0 ^= self.0 << 13;
            self.0 ^= self.0 >> 7;
            self.0 ^= self.0 << 17;
            (self.0 >> 11) as f64 / (1u64 << 53) as f64
        }
    }

    /// A jittered `nx×ny` grid on `[0,1]²` (z = 0) with random diagonals.
    pub(crate) fn planar_grid(nx: usize, ny: usize, jitter: f64, seed: u64) -> Mesh {
        let mut rng = Rng(seed | 1);
        let mut positions = Vec::new();
        for j in 0..ny {
            for i in 0..nx {
                let mut x = i as f64 / (nx - 1) as f64;
                let mut y = j as f64 / (ny - 1) as f64;
                if i > 0 && i + 1 < nx && j > 0 && j + 1 < ny {
                    x += (rng.next() - 0.5) * jitter / (nx - 1) as f64;
                    y += (rng.next() - 0.5) * jitter / (ny - 1) as f64;
                }
                positions.push([x, y, 0.0]);
            }
        }
        let mut triangles = Vec::new();
        for j in 0..ny - 1 {
            for i in 0..nx - 1 {
                let a = (j * nx + i) as u32;
                let b = a + 1;
                let c = a + nx as u32;
                let d = c + 1;
                if rng.next() < 0.5 {
                    triangles.push([a, b, d]);
                    triangles.push([a, d, c]);
                } else {
                    triangles.push([a, b, c]);
                    triangles.push([b, d, c]);
                }
            }
        }
        Mesh {
            positions,
            triangles,
            uvs: None,
            morph_targets: Vec::new(),
        }
    }

    /// An icosphere of radius `r` after `levels` subdivisions.
    pub(crate) fn icosphere(levels: usize, r: f64) -> Mesh {
        let t = (1.0 + 5f64.sqrt()) / 2.0;
        let mut positions: Vec<[f64; 3]> = vec![
            [-1., t, 0.],
            [1., t, 0.],
            [-1., -t, 0.],
            [1., -t, 0.],
            [0., -1., t],
            [0., 1., t],
            [0., -1., -t],
            [0., 1., -t],
            [t, 0., -1.],
            [t, 0., 1.],
            [-t, 0., -1.],
            [-t, 0., 1.],
        ];
        let mut triangles: Vec<[u32; 3]> = vec![
            [0, 11, 5],
            [0, 5, 1],
            [0, 1, 7],
            [0, 7, 10],
            [0, 10, 11],
            [1, 5, 9],
            [5, 11, 4],
            [11, 10, 2],
            [10, 7, 6],
            [7, 1, 8],
            [3, 9, 4],
            [3, 4, 2],
            [3, 2, 6],
            [3, 6, 8],
            [3, 8, 9],
            [4, 9, 5],
            [2, 4, 11],
            [6, 2, 10],
            [8, 6, 7],
            [9, 8, 1],
        ];
        for _ in 0..levels {
            let mut mid = std::collections::HashMap::new();
            let mut next = Vec::new();
            let mut midpoint = |a: u32, b: u32, pos: &mut Vec<[f64; 3]>| -> u32 {
                *mid.entry((a.min(b), a.max(b))).or_insert_with(|| {
                    let p =
                        crate::geom::scale(crate::geom::add(pos[a as usize], pos[b as usize]), 0.5);
                    pos.push(p);
                    (pos.len() - 1) as u32
                })
            };
            for &[a, b, c] in &triangles {
                let ab = midpoint(a, b, &mut positions);
                let bc = midpoint(b, c, &mut positions);
                let ca = midpoint(c, a, &mut positions);
                next.extend([[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]);
            }
            triangles = next;
        }
        for p in &mut positions {
            *p = crate::geom::scale(*p, r / crate::geom::norm(*p));
        }
        Mesh {
            positions,
            triangles,
            uvs: None,
            morph_targets: Vec::new(),
        }
    }
}
