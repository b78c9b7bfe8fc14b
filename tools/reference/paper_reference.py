#!/usr/bin/env python3
"""The paper's deformation in NumPy + CHOLMOD: the speed reference of `visage-bench --speed-only` (with VISAGE_REFERENCE_PYTHON).

Zhao & Tai's per-frame scheme on the dual Laplacian of Au et al. (docs/algorithms.md §2), written
the way an evaluation script would write it: SciPy sparse matrices, one CHOLMOD factor per session,
and per frame the fixed-point iteration "solve, re-orient every dual coordinate along its neighbour
plane's normal, keep its length" until the largest vertex move is below `tolerance · diagonal`,
warm-started from the previous frame (spec §6.3.3), at most `max_iterations` solves.

The system is the one visage builds with its defaults: the dual rows (interior rows with the
projection weights and the closed form `+w_k/3` at p_k, `−w_k/3` at o_k; faces with fewer than three
neighbours, or weights beyond ±10, or a degenerate neighbour triangle, as "fixed" boundary rows with
uniform weights and their rest vector kept), soft handles of weight `w_h`, anchors held at rest with
weight `w_a`, and the uniform-Laplacian regulariser `ε L_uᵀ L_u` on the displacement.

Needs numpy, scipy and scikit-sparse (CHOLMOD):

    python3 -m venv /tmp/ref && /tmp/ref/bin/pip install numpy scipy scikit-sparse==0.4.12
    VISAGE_REFERENCE_PYTHON=/tmp/ref/bin/python3 target/release/visage-bench --reference

Input (argv[1], JSON): vertices (n×3, welded), triangles (m×3), features (vertex indices), anchors
(vertex indices), handle_weight, anchor_weight, regularizer, tolerance, max_iterations, and frames
(each a list of one 3D displacement per feature, mesh units). Output: a JSON line on stdout with
the factor time and each frame's milliseconds and solve count; the frames' positions (float32,
frame-major, n×3 each, in the input's coordinates) are written to argv[2].
"""
import json
import sys
import time

import numpy as np
import scipy.sparse as sp
from sksparse.cholmod import cholesky


def face_adjacency(tri):
    """nbr[f][k]: the face across edge k = (t[k], t[k+1]), or -1 (boundary or non-manifold)."""
    m = len(tri)
    edges = {}
    for f, t in enumerate(tri):
        for k in range(3):
            a, b = int(t[k]), int(t[(k + 1) % 3])
            edges.setdefault((min(a, b), max(a, b)), []).append((f, k))
    nbr = -np.ones((m, 3), dtype=np.int64)
    for faces in edges.values():
        if len(faces) == 2:
            (f, k), (g, l) = faces
            nbr[f, k] = g
            nbr[g, l] = f
    return nbr


def dual_rows(v, tri, nbr):
    """Rows of L̃D, each rotating row's height h_f (None for boundary rows) and rest vectors."""
    cents = v[tri].mean(axis=1)
    mean_edge = np.linalg.norm(v[tri[:, 1]] - v[tri[:, 0]], axis=1).mean()
    min_area2 = 1e-6 * mean_edge * mean_edge
    rows, cols, vals = [], [], []
    row_face, heights, rest = [], [], []
    for f, t in enumerate(tri):
        r = len(row_face)
        nb = nbr[f]
        if (nb >= 0).all():
            p = cents[nb]
            n = np.cross(p[1] - p[0], p[2] - p[0])
            a2 = np.linalg.norm(n)
            if a2 >= min_area2:
                n = n / a2
                h = np.dot(cents[f] - p[0], n)
                q = cents[f] - h * n
                w0 = np.dot(np.cross(p[1] - q, p[2] - q), n) / a2
                w1 = np.dot(np.cross(p[2] - q, p[0] - q), n) / a2
                w = np.array([w0, w1, 1.0 - w0 - w1])
                if np.all(np.abs(w) <= 10.0):
                    pk = [t[2], t[0], t[1]]
                    for k in range(3):
                        e = {int(t[k]), int(t[(k + 1) % 3])}
                        other = tri[nb[k]]
                        o = next((int(x) for x in other if int(x) not in e), int(other[0]))
                        rows += [r, r]
                        cols += [int(pk[k]), o]
                        vals += [w[k] / 3.0, -w[k] / 3.0]
                    row_face.append(f)
                    heights.append(h)
                    rest.append(cents[f] - w @ p)
                    continue
        present = [int(j) for j in nb if j >= 0]
        if not present:
            continue
        k = float(len(present))
        for x in t:
            rows.append(r)
            cols.append(int(x))
            vals.append(1.0 / 3.0)
        for j in present:
            for x in tri[j]:
                rows.append(r)
                cols.append(int(x))
                vals.append(-1.0 / (3.0 * k))
        row_face.append(f)
        heights.append(None)
        rest.append(cents[f] - cents[present].mean(axis=0))
    n_rows = len(row_face)
    ld = sp.csr_matrix((vals, (rows, cols)), shape=(n_rows, len(v)))
    return ld, np.array(row_face), heights, np.array(rest)


def uniform_laplacian(n, tri):
    """The graph Laplacian A − diag(degree) (visage's `L_u`)."""
    e = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    a = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    a = ((a + a.T) > 0).astype(float)
    return a - sp.diags(np.asarray(a.sum(axis=1)).ravel())


def main():
    job = json.load(open(sys.argv[1]))
    v_in = np.array(job["vertices"], dtype=float)
    tri = np.array(job["triangles"], dtype=np.int64)
    centre = 0.5 * (v_in.min(axis=0) + v_in.max(axis=0))
    v0 = v_in - centre
    n = len(v0)
    diag = np.linalg.norm(v0.max(axis=0) - v0.min(axis=0))
    feats = np.array(job["features"], dtype=np.int64)
    anchors = np.array(job.get("anchors", []), dtype=np.int64)
    wh, wa = job["handle_weight"], job["anchor_weight"]
    eps = job["regularizer"]
    tol = job["tolerance"] * diag
    max_it = job["max_iterations"]

    t0 = time.perf_counter()
    nbr = face_adjacency(tri)
    ld, row_face, heights, rest = dual_rows(v0, tri, nbr)
    rot = np.array([h is not None for h in heights])
    hf = np.array([h if h is not None else 0.0 for h in heights])
    rot_nbr = nbr[row_face[rot]]
    hf_rot = hf[rot]
    sh = sp.csr_matrix((np.ones(len(feats)), (np.arange(len(feats)), feats)), shape=(len(feats), n))
    m = (ld.T @ ld + wh * wh * (sh.T @ sh)).tocsc()
    const = np.zeros((n, 3))
    if len(anchors):
        sa = sp.csr_matrix((np.ones(len(anchors)), (np.arange(len(anchors)), anchors)), shape=(len(anchors), n))
        m = m + wa * wa * (sa.T @ sa)
        const += wa * wa * (sa.T @ v0[anchors])
    if eps > 0:
        lu = uniform_laplacian(n, tri)
        m = m + eps * (lu.T @ lu)
        const += eps * (lu.T @ (lu @ v0))
    factor = cholesky(sp.csc_matrix(m))
    build_ms = 1e3 * (time.perf_counter() - t0)

    def targets(v):
        c = v[tri].sum(axis=1)
        p0, p1, p2 = c[rot_nbr[:, 0]], c[rot_nbr[:, 1]], c[rot_nbr[:, 2]]
        nrm = np.cross(p1 - p0, p2 - p0)
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
        out = rest.copy()
        out[rot] = hf_rot[:, None] * nrm
        return out

    out = open(sys.argv[2], "wb")
    times, solves = [], []
    prev = v0
    for d in job["frames"]:
        t = time.perf_counter()
        d = np.array(d, dtype=float)
        rhs_c = const + wh * wh * (sh.T @ (v0[feats] + d))
        v = prev if np.any(d) else v0
        delta = targets(v)
        v_old = None
        for it in range(1, max_it + 1):
            v = factor(rhs_c + ld.T @ delta)
            if v_old is not None and np.linalg.norm(v - v_old, axis=1).max() < tol:
                break
            v_old = v
            delta = targets(v)
        times.append(1e3 * (time.perf_counter() - t))
        solves.append(it)
        prev = v
        out.write((v + centre).astype("<f4").tobytes())
    out.close()
    print(json.dumps({"build_ms": build_ms, "ms": times, "solves": solves, "rows": int(ld.shape[0])}))


if __name__ == "__main__":
    main()
