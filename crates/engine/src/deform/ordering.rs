//! Geometric nested dissection: a fill-reducing ordering for the normal
//! matrix that uses the vertex positions.
//!
//! The vertices are split recursively at the median of the longest
//! bounding-box axis; the vertices of the smaller side that touch the other
//! side (in the matrix graph, the 2-ring of the mesh) form the separator,
//! ordered after both halves. Parts of at most [`LEAF`] vertices keep their
//! order. On the surface meshes of this service separators have `O(√n)`
//! vertices, so the factor has `O(n log n)` non-zeros, where minimum-degree
//! orderings (AMD) grow faster on large meshes in theory. Measured on the
//! sample face it is on a par with AMD (13k: 1.72 M vs 1.44 M non-zeros,
//! 200k: 40.8 M vs 40.3 M; METIS, tried outside the repo, gave 31.0 M at
//! 200k but a solve only 8% faster), so AMD stays the default; the bench
//! compares both.

use sprs::CsMat;

/// Parts this small are not split further.
pub(crate) const LEAF: usize = 1024;

/// Returns `perm` with `perm[new] = old` for the symmetric matrix whose upper
/// triangle is `upper` (CSC), with `coords[i]` the position of unknown `i`.
pub(crate) fn nested_dissection(upper: &CsMat<f64>, coords: &[[f64; 3]]) -> Vec<usize> {
    let n = upper.cols();
    // symmetric adjacency from the upper triangle
    let mut deg = vec![0usize; n];
    for (j, col) in upper.outer_iterator().enumerate() {
        for (i, _) in col.iter() {
            if i != j {
                deg[i] += 1;
                deg[j] += 1;
            }
        }
    }
    let mut start = vec![0usize; n + 1];
    for i in 0..n {
        start[i + 1] = start[i] + deg[i];
    }
    let mut fill = start.clone();
    let mut adj = vec![0u32; start[n]];
    for (j, col) in upper.outer_iterator().enumerate() {
        for (i, _) in col.iter() {
            if i != j {
                adj[fill[i]] = j as u32;
                fill[i] += 1;
                adj[fill[j]] = i as u32;
                fill[j] += 1;
            }
        }
    }
    let mut part = vec![0u32; n];
    let mut next_id = 1u32;
    let mut out = Vec::with_capacity(n);
    // explicit stack: (vertices, emitted-after separator)
    enum Task {
        Split(Vec<u32>),
        Emit(Vec<u32>),
    }
    let mut stack = vec![Task::Split((0..n as u32).collect())];
    while let Some(task) = stack.pop() {
        let mut set = match task {
            Task::Emit(sep) => {
                out.extend(sep.iter().map(|&v| v as usize));
                continue;
            }
            Task::Split(set) => set,
        };
        if set.len() <= LEAF {
            amd_leaf(&set, &start, &adj, &mut part, &mut next_id, &mut out);
            continue;
        }
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for &v in &set {
            let p = coords[v as usize];
            for k in 0..3 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
        let axis = (0..3)
            .max_by(|&a, &b| (hi[a] - lo[a]).total_cmp(&(hi[b] - lo[b])))
            .unwrap_or(0);
        let mid = set.len() / 2;
        set.select_nth_unstable_by(mid, |&a, &b| {
            coords[a as usize][axis].total_cmp(&coords[b as usize][axis])
        });
        let right = set.split_off(mid);
        let mut left = set;
        let (id_l, id_r) = (next_id, next_id + 1);
        next_id += 2;
        for &v in &left {
            part[v as usize] = id_l;
        }
        for &v in &right {
            part[v as usize] = id_r;
        }
        let touches = |v: u32, other: u32, part: &[u32]| {
            adj[start[v as usize]..start[v as usize + 1]]
                .iter()
                .any(|&u| part[u as usize] == other)
        };
        let sep_l = left.iter().filter(|&&v| touches(v, id_r, &part)).count();
        let sep_r = right.iter().filter(|&&v| touches(v, id_l, &part)).count();
        let (mut from, keep, other) = if sep_l <= sep_r {
            (left, right, id_r)
        } else {
            (right, std::mem::take(&mut left), id_l)
        };
        let mut sep = Vec::new();
        from.retain(|&v| {
            let s = touches(v, other, &part);
            if s {
                sep.push(v);
            }
            !s
        });
        // separator last, so push it first
        stack.push(Task::Emit(sep));
        stack.push(Task::Split(keep));
        stack.push(Task::Split(from));
    }
    out
}

/// Orders a leaf part with faer's AMD on its induced subgraph.
fn amd_leaf(
    set: &[u32],
    start: &[usize],
    adj: &[u32],
    part: &mut [u32],
    next_id: &mut u32,
    out: &mut Vec<usize>,
) {
    use faer::dyn_stack::{MemBuffer, MemStack};
    let id = *next_id;
    *next_id += 1;
    let mut local = std::collections::HashMap::with_capacity(set.len());
    for (k, &v) in set.iter().enumerate() {
        part[v as usize] = id;
        local.insert(v, k);
    }
    let m = set.len();
    let mut col_ptr = vec![0usize; m + 1];
    let mut rows: Vec<usize> = Vec::new();
    for (j, &v) in set.iter().enumerate() {
        let mut c: Vec<usize> = adj[start[v as usize]..start[v as usize + 1]]
            .iter()
            .filter(|&&u| part[u as usize] == id)
            .filter_map(|u| local.get(u).copied())
            .filter(|&i| i < j)
            .collect();
        c.push(j);
        c.sort_unstable();
        c.dedup();
        rows.extend(c);
        col_ptr[j + 1] = rows.len();
    }
    let sym = faer::sparse::SymbolicSparseColMatRef::new_checked(m, m, &col_ptr, None, &rows);
    let mut perm = vec![0usize; m];
    let mut inv = vec![0usize; m];
    let mut buf = MemBuffer::new(faer::sparse::linalg::amd::order_scratch::<usize>(
        m,
        rows.len(),
    ));
    match faer::sparse::linalg::amd::order(
        &mut perm,
        &mut inv,
        sym,
        Default::default(),
        MemStack::new(&mut buf),
    ) {
        Ok(_) => out.extend(perm.iter().map(|&k| set[k] as usize)),
        Err(_) => out.extend(set.iter().map(|&v| v as usize)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn is_a_permutation_with_fill_close_to_amd() {
        let face = crate::mesh::procedural::procedural_face(6000);
        let lu = crate::laplacian::uniform_rows(face.mesh.positions.len(), &face.mesh.triangles);
        // upper triangle of L_uᵀL_u + I (2-ring pattern, SPD)
        let m = &(&lu.transpose_view().to_csr() * &lu) + &CsMat::<f64>::eye(lu.rows());
        let mut t = sprs::TriMat::new((m.rows(), m.cols()));
        for (v, (i, j)) in m.iter() {
            if i <= j {
                t.add_triplet(i, j, *v);
            }
        }
        let upper = t.to_csc();
        let p = nested_dissection(&upper, &face.mesh.positions);
        let mut seen = vec![false; p.len()];
        for &i in &p {
            assert!(!seen[i]);
            seen[i] = true;
        }
        assert_eq!(p.len(), upper.cols());
        let nd = crate::deform::factor::Factor::with_ordering(&upper, Some(&p)).unwrap();
        let amd = crate::deform::factor::Factor::new(&upper).unwrap();
        // the inverse permutation (a wrong reading of perm) fills far more
        let mut inv = vec![0; p.len()];
        for (a, &b) in p.iter().enumerate() {
            inv[b] = a;
        }
        let wrong = crate::deform::factor::Factor::with_ordering(&upper, Some(&inv)).unwrap();
        assert!(
            nd.nnz() * 2 < wrong.nnz(),
            "nd {} inverse {}",
            nd.nnz(),
            wrong.nnz()
        );
        assert!(
            nd.nnz() * 2 < amd.nnz() * 3,
            "nd {} amd {}",
            nd.nnz(),
            amd.nnz()
        );
    }
}
