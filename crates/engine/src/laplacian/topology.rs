//! Face adjacency across edges, with boundary and non-manifold detection.

/// Per-face neighbours across each edge and edge-quality counts.
#[derive(Debug, Clone)]
pub struct FaceAdjacency {
    /// `nbr[f][k]` is the face across edge `k` of face `f = (a,b,c)`
    /// (`k=0:(a,b)`, `k=1:(b,c)`, `k=2:(c,a)`), or [`FaceAdjacency::NONE`]
    /// on a boundary edge, a non-manifold edge, or an edge whose two faces
    /// disagree in orientation.
    pub nbr: Vec<[u32; 3]>,
    /// Undirected edges with exactly one face.
    pub boundary_edges: usize,
    /// Undirected edges with more than two faces, or two faces of opposite
    /// orientation (treated as boundary).
    pub nonmanifold_edges: usize,
}

impl FaceAdjacency {
    /// No neighbour.
    pub const NONE: u32 = u32::MAX;

    /// Builds the adjacency of `triangles` (indices into any vertex set).
    pub fn new(triangles: &[[u32; 3]]) -> FaceAdjacency {
        // (min, max, face, k, forward?)
        let mut edges: Vec<(u32, u32, u32, u8, bool)> = Vec::with_capacity(triangles.len() * 3);
        for (f, t) in triangles.iter().enumerate() {
            for k in 0..3 {
                let (a, b) = (t[k], t[(k + 1) % 3]);
                edges.push((a.min(b), a.max(b), f as u32, k as u8, a < b));
            }
        }
        edges.sort_unstable();
        let mut nbr = vec![[Self::NONE; 3]; triangles.len()];
        let (mut boundary, mut nonmanifold) = (0, 0);
        let mut i = 0;
        while i < edges.len() {
            let mut j = i + 1;
            while j < edges.len() && edges[j].0 == edges[i].0 && edges[j].1 == edges[i].1 {
                j += 1;
            }
            match j - i {
                1 => boundary += 1,
                2 => {
                    let (e, g) = (edges[i], edges[i + 1]);
                    if e.4 != g.4 {
                        nbr[e.2 as usize][e.3 as usize] = g.2;
                        nbr[g.2 as usize][g.3 as usize] = e.2;
                    } else {
                        nonmanifold += 1;
                    }
                }
                _ => nonmanifold += 1,
            }
            i = j;
        }
        FaceAdjacency {
            nbr,
            boundary_edges: boundary,
            nonmanifold_edges: nonmanifold,
        }
    }
}

/// Connected components of the vertex graph of `triangles` over `n`
/// vertices. Returns the component id of each vertex (vertices in no
/// triangle get their own ids) and the component count.
pub(crate) fn vertex_components(n: usize, triangles: &[[u32; 3]]) -> (Vec<u32>, usize) {
    let mut parent: Vec<u32> = (0..n as u32).collect();
    fn find(p: &mut [u32], mut x: u32) -> u32 {
        while p[x as usize] != x {
            p[x as usize] = p[p[x as usize] as usize];
            x = p[x as usize];
        }
        x
    }
    for t in triangles {
        let a = find(&mut parent, t[0]);
        for &v in &t[1..] {
            let b = find(&mut parent, v);
            let a2 = find(&mut parent, a);
            if a2 != b {
                parent[b as usize] = a2;
            }
        }
    }
    let mut id = vec![u32::MAX; n];
    let mut comp = vec![0u32; n];
    let mut count = 0u32;
    for v in 0..n as u32 {
        let r = find(&mut parent, v) as usize;
        if id[r] == u32::MAX {
            id[r] = count;
            count += 1;
        }
        comp[v as usize] = id[r];
    }
    (comp, count as usize)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn two_triangles_share_one_edge() {
        let adj = FaceAdjacency::new(&[[0, 1, 2], [2, 1, 3]]);
        assert_eq!(adj.nbr[0][1], 1);
        assert_eq!(adj.nbr[1][0], 0);
        assert_eq!(adj.boundary_edges, 4);
        assert_eq!(adj.nonmanifold_edges, 0);
    }

    #[test]
    fn a_fin_is_non_manifold() {
        let adj = FaceAdjacency::new(&[[0, 1, 2], [1, 0, 3], [0, 1, 4]]);
        assert_eq!(adj.nonmanifold_edges, 1);
        assert!(adj.nbr.iter().all(|n| n[0] == FaceAdjacency::NONE));
    }

    #[test]
    fn components_split() {
        let (c, k) = vertex_components(6, &[[0, 1, 2], [3, 4, 5]]);
        assert_eq!(k, 2);
        assert_ne!(c[0], c[3]);
    }
}
