//! Welding coincident vertices for the solve.
//!
//! Real assets split vertices along UV and normal seams, so one surface point
//! appears as several vertices. The operators must see one vertex there, or
//! the seam opens. [`Weld`] maps every referenced upload vertex to a welded
//! vertex (positions within `tolerance` merge, first occurrence wins);
//! results are scattered back to every upload vertex of a welded vertex, so
//! the seam copies move together. Unreferenced upload vertices map to
//! `None` and pass through unchanged.

use super::Mesh;
use crate::index::WeldedVertex;
use std::collections::HashMap;

/// The welded mesh and its maps to and from upload order.
#[derive(Debug, Clone)]
pub struct Weld {
    /// Per upload vertex: its welded vertex (`None`: no triangle uses it).
    pub of_upload: Vec<Option<WeldedVertex>>,
    /// Per welded vertex: the first upload vertex welded into it.
    pub representative: Vec<u32>,
    /// Welded positions (the representative's), mesh units.
    pub positions: Vec<[f64; 3]>,
    /// Triangles on welded vertices; triangles that collapsed (two corners on
    /// one welded vertex) are removed and counted in `collapsed_triangles`.
    pub triangles: Vec<[u32; 3]>,
    /// Triangles dropped because two corners welded together.
    pub collapsed_triangles: usize,
    /// Upload vertices merged into an earlier one.
    pub merged_vertices: usize,
}

impl Weld {
    /// Welds `mesh` with an absolute `tolerance` in mesh units (0 merges only
    /// bit-identical positions).
    pub fn new(mesh: &Mesh, tolerance: f64) -> Weld {
        let n = mesh.positions.len();
        let mut referenced = vec![false; n];
        for t in &mesh.triangles {
            for &i in t {
                referenced[i as usize] = true;
            }
        }
        let (lo, _) = mesh.bounds();
        let cell = if tolerance > 0.0 { tolerance } else { 1.0 };
        let key = |p: [f64; 3]| -> [i64; 3] {
            [0, 1, 2].map(|k| ((p[k] - lo[k]) / cell).floor().clamp(-9e18, 9e18) as i64)
        };
        let mut grid: HashMap<[i64; 3], Vec<u32>> = HashMap::new();
        let mut exact: HashMap<[u64; 3], u32> = HashMap::new();
        let mut of_upload: Vec<Option<WeldedVertex>> = vec![None; n];
        let mut of_upload_raw = vec![0u32; n];
        let mut representative = Vec::new();
        let mut positions: Vec<[f64; 3]> = Vec::new();
        let mut merged = 0;
        for (i, &p) in mesh.positions.iter().enumerate() {
            if !referenced[i] {
                continue;
            }
            let found = if tolerance > 0.0 {
                let k = key(p);
                let mut best: Option<(f64, u32)> = None;
                for dx in -1..=1 {
                    for dy in -1..=1 {
                        for dz in -1..=1 {
                            if let Some(list) = grid.get(&[k[0] + dx, k[1] + dy, k[2] + dz]) {
                                for &w in list {
                                    let d = crate::geom::norm(crate::geom::sub(
                                        positions[w as usize],
                                        p,
                                    ));
                                    if d <= tolerance && best.is_none_or(|b| d < b.0) {
                                        best = Some((d, w));
                                    }
                                }
                            }
                        }
                    }
                }
                best.map(|b| b.1)
            } else {
                exact.get(&p.map(f64::to_bits)).copied()
            };
            match found {
                Some(w) => {
                    of_upload[i] = Some(WeldedVertex::new(w as usize));
                    of_upload_raw[i] = w;
                    merged += 1;
                }
                None => {
                    let w = positions.len() as u32;
                    positions.push(p);
                    representative.push(i as u32);
                    of_upload[i] = Some(WeldedVertex::new(w as usize));
                    of_upload_raw[i] = w;
                    if tolerance > 0.0 {
                        grid.entry(key(p)).or_default().push(w);
                    } else {
                        exact.insert(p.map(f64::to_bits), w);
                    }
                }
            }
        }
        let mut triangles = Vec::with_capacity(mesh.triangles.len());
        let mut collapsed = 0;
        for t in &mesh.triangles {
            let w = t.map(|i| of_upload_raw[i as usize]);
            if w[0] == w[1] || w[1] == w[2] || w[0] == w[2] {
                collapsed += 1;
            } else {
                triangles.push(w);
            }
        }
        Weld {
            of_upload,
            representative,
            positions,
            triangles,
            collapsed_triangles: collapsed,
            merged_vertices: merged,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seam_copies_merge_and_unused_are_marked() {
        // Two triangles sharing an edge whose vertices are duplicated (a seam),
        // plus an unreferenced vertex.
        let mesh = Mesh {
            positions: vec![
                [0., 0., 0.],
                [1., 0., 0.],
                [0., 1., 0.],
                [1., 0., 0.],
                [0., 1., 0.],
                [1., 1., 0.],
                [9., 9., 9.],
            ],
            triangles: vec![[0, 1, 2], [3, 5, 4]],
            uvs: None,
            morph_targets: Vec::new(),
        };
        let w = Weld::new(&mesh, 1e-9);
        assert_eq!(w.positions.len(), 4);
        assert_eq!(w.of_upload[3], w.of_upload[1]);
        assert_eq!(w.of_upload[4], w.of_upload[2]);
        assert_eq!(w.of_upload[6], None);
        assert_eq!(w.merged_vertices, 2);
        assert_eq!(w.triangles[1], [1, 3, 2]);
    }
}
