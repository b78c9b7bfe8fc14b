//! `anchors: "auto"`: hold the skull, scalp, ears and neck at rest.
//!
//! The handles (features or landmarks) cover the face. A vertex whose
//! geodesic distance (Dijkstra over the welded mesh's edges, so UV seams do
//! not cut paths) to the nearest handle is more than `factor × r` is
//! anchored, with `r` the handle layout's radius: the largest distance of a
//! handle from the handles' centroid. With the default factor (1.0,
//! measured on the ICT face in `visage-bench`) the whole face between and
//! around the handles stays free, and the back of the head, the scalp above
//! the brows' reach and the neck are held.
//!
//! Vertices are mesh units; the result is upload-order vertex ids, one per
//! welded vertex (the first upload copy), never a handle vertex.

use crate::geom::{norm, sub};
use crate::mesh::Mesh;
use crate::mesh::weld::Weld;
use std::cmp::Reverse;
use std::collections::BinaryHeap;

/// Default radius factor of `anchors: "auto"`.
pub const AUTO_ANCHOR_FACTOR: f64 = 1.0;

/// Upload vertices to anchor, given the handle vertices (upload ids, with
/// their rest positions `handle_points`), and the weld tolerance (fraction
/// of the bounding-box diagonal, as in the session options).
pub fn auto_anchors(
    mesh: &Mesh,
    handle_vertices: &[usize],
    handle_points: &[[f64; 3]],
    factor: f64,
    weld_tolerance: f64,
) -> Vec<usize> {
    if handle_points.is_empty() {
        return Vec::new();
    }
    let weld = Weld::new(
        mesh,
        weld_tolerance * mesh.diagonal().max(f64::MIN_POSITIVE),
    );
    let nw = weld.positions.len();
    let k = handle_points.len() as f64;
    let mut c = [0.0; 3];
    for p in handle_points {
        for a in 0..3 {
            c[a] += p[a] / k;
        }
    }
    let r = handle_points
        .iter()
        .map(|p| norm(sub(*p, c)))
        .fold(0.0, f64::max);
    let radius = factor * r;
    // adjacency of the welded mesh
    let mut nbr: Vec<Vec<u32>> = vec![Vec::new(); nw];
    for t in &weld.triangles {
        for j in 0..3 {
            let (a, b) = (t[j], t[(j + 1) % 3]);
            nbr[a as usize].push(b);
            nbr[b as usize].push(a);
        }
    }
    let mut dist = vec![f64::INFINITY; nw];
    let mut heap = BinaryHeap::new();
    let mut is_handle = vec![false; nw];
    for &v in handle_vertices {
        if let Some(w) = weld.of_upload.get(v).copied().flatten().map(|w| w.raw()) {
            dist[w as usize] = 0.0;
            is_handle[w as usize] = true;
            heap.push(Reverse((0u64, w)));
        }
    }
    // f64 distances as ordered bits (non-negative, so the order holds)
    while let Some(Reverse((bits, v))) = heap.pop() {
        let d = f64::from_bits(bits);
        if d > dist[v as usize] {
            continue;
        }
        if d > radius {
            continue;
        }
        for &u in &nbr[v as usize] {
            let nd = d + norm(sub(weld.positions[v as usize], weld.positions[u as usize]));
            if nd < dist[u as usize] {
                dist[u as usize] = nd;
                heap.push(Reverse((nd.to_bits(), u)));
            }
        }
    }
    // components without a handle stay infinite: the session holds them
    // anyway, so only anchor vertices that a handle's component reaches
    let (comp, ncomp) = crate::laplacian::topology::vertex_components(nw, &weld.triangles);
    let mut active = vec![false; ncomp];
    for (w, &h) in is_handle.iter().enumerate() {
        if h {
            active[comp[w] as usize] = true;
        }
    }
    (0..nw)
        .filter(|&w| active[comp[w] as usize] && !is_handle[w] && dist[w] > radius)
        .map(|w| weld.representative[w] as usize)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn far_vertices_are_held_near_ones_free() {
        // a 21×21 grid, one handle in the middle
        let n = 21;
        let mut m = Mesh::default();
        for j in 0..n {
            for i in 0..n {
                m.positions.push([i as f64, j as f64, 0.0]);
            }
        }
        for j in 0..n - 1 {
            for i in 0..n - 1 {
                let a = (j * n + i) as u32;
                m.triangles.push([a, a + 1, a + n as u32 + 1]);
                m.triangles.push([a, a + n as u32 + 1, a + n as u32]);
            }
        }
        let centre = 10 * n + 10;
        let handles = [centre, centre - 3, centre + 3];
        let pts: Vec<[f64; 3]> = handles.iter().map(|&h| m.positions[h]).collect();
        // r = 3, radius = 2 × 3 = 6 (geodesic ≥ Euclidean)
        let a = auto_anchors(&m, &handles, &pts, 2.0, 1e-6);
        assert!(!a.contains(&centre));
        assert!(a.contains(&0));
        assert!(!a.contains(&(centre + 5)) && !a.contains(&(centre + 8)));
        assert!(a.contains(&(centre + 10)) || centre % n + 10 >= n);
        // geodesic ≥ Euclidean / √2 on this grid, so every anchor is > 6/√2 away
        assert!(a.iter().all(|&v| {
            pts.iter()
                .map(|q| norm(sub(m.positions[v], *q)))
                .fold(f64::INFINITY, f64::min)
                > 4.0
        }));
    }
}
