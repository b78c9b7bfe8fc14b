//! Tests of `deform/factor.rs`.

use super::*;
use sprs::TriMat;

#[test]
fn solves_a_tridiagonal_system() {
    let n = 50;
    let mut t = TriMat::new((n, n));
    for i in 0..n {
        t.add_triplet(i, i, 4.0);
        if i + 1 < n {
            t.add_triplet(i, i + 1, -1.0);
        }
    }
    let f = Factor::new(&t.to_csc()).unwrap();
    let x: Vec<f64> = (0..n).map(|i| (i as f64).sin()).collect();
    let mut b: Vec<[f64; 3]> = (0..n)
        .map(|i| {
            let v = 4.0 * x[i]
                - if i > 0 { x[i - 1] } else { 0.0 }
                - if i + 1 < n { x[i + 1] } else { 0.0 };
            [v, 2.0 * v, -v]
        })
        .collect();
    f.solve3(&mut b, &mut Solve3Scratch::default());
    for i in 0..n {
        assert!((b[i][0] - x[i]).abs() < 1e-12);
        assert!((b[i][1] - 2.0 * x[i]).abs() < 1e-12);
        assert!((b[i][2] + x[i]).abs() < 1e-12);
    }
}

/// A 2D grid Laplacian plus a diagonal shift: big enough for faer to
/// build real supernodes, so the hand-written solve walks every case
/// (blocked columns, remainders, empty patterns).
fn grid_matrix(side: usize) -> CsMat<f64> {
    let n = side * side;
    let mut t = TriMat::new((n, n));
    for r in 0..side {
        for c in 0..side {
            let i = r * side + c;
            t.add_triplet(i, i, 4.5 + (i % 7) as f64 * 0.1);
            if c + 1 < side {
                t.add_triplet(i, i + 1, -1.0);
            }
            if r + 1 < side {
                t.add_triplet(i, i + side, -1.0);
            }
            if r + 1 < side && c + 1 < side {
                t.add_triplet(i, i + side + 1, -0.25);
            }
        }
    }
    t.to_csc()
}

#[test]
fn many_columns_solve_like_one_at_a_time() {
    let side = 40;
    let f = Factor::new(&grid_matrix(side)).unwrap();
    let n = side * side;
    let frames: Vec<Vec<[f64; 3]>> = (0..4)
        .map(|k| {
            (0..n)
                .map(|i| {
                    let x = (i + 7 * k) as f64;
                    [x.sin(), (0.3 * x).cos(), k as f64 - 1.0]
                })
                .collect()
        })
        .collect();
    let mut cm = vec![0.0; 12 * n];
    for (k, b) in frames.iter().enumerate() {
        for (i, v) in b.iter().enumerate() {
            for q in 0..3 {
                cm[(3 * k + q) * n + i] = v[q];
            }
        }
    }
    let mut s = Solve3Scratch::default();
    assert!(f.solve_columns(&mut cm, 12, &mut s));
    assert!(!f.solve_columns(&mut cm[..5], 12, &mut s), "length checked");
    for (k, b) in frames.iter().enumerate() {
        let mut one = b.clone();
        f.solve3(&mut one, &mut s);
        for (i, v) in one.iter().enumerate() {
            for q in 0..3 {
                let got = cm[(3 * k + q) * n + i];
                assert!((got - v[q]).abs() < 1e-12 * (1.0 + v[q].abs()));
            }
        }
    }
}

#[test]
fn interleaved_solve_matches_faer() {
    for side in [3, 17, 60] {
        let f = Factor::new(&grid_matrix(side)).unwrap();
        let n = side * side;
        let b: Vec<[f64; 3]> = (0..n)
            .map(|i| {
                let x = i as f64;
                [x.sin(), (0.3 * x).cos(), 1.0 + (x * 0.01)]
            })
            .collect();
        let mut ours = b.clone();
        let mut theirs = b.clone();
        let mut s = Solve3Scratch::default();
        f.solve3(&mut ours, &mut s);
        assert!(f.solve3_faer(&mut theirs, &mut s));
        for (a, t) in ours.iter().zip(&theirs) {
            for q in 0..3 {
                assert!(
                    (a[q] - t[q]).abs() < 1e-12 * (1.0 + t[q].abs()),
                    "{a:?} vs {t:?}"
                );
            }
        }
        // And it really solves M x = b: check the residual with the
        // full symmetric matrix built from the upper triangle.
        let m = grid_matrix(side);
        let mut r = b.clone();
        for (j, col) in m.outer_iterator().enumerate() {
            for (i, &v) in col.iter() {
                for q in 0..3 {
                    r[i][q] -= v * ours[j][q];
                    if i != j {
                        r[j][q] -= v * ours[i][q];
                    }
                }
            }
        }
        let worst = r.iter().flatten().fold(0.0f64, |a, v| a.max(v.abs()));
        assert!(worst < 1e-10, "side {side}: residual {worst}");
    }
}

#[test]
fn portable_and_simd_kernels_agree() {
    let f = Factor::new(&grid_matrix(45)).unwrap();
    let Values::Double(v) = &f.values else {
        unreachable!("fresh factors are f64")
    };
    let b: Vec<[f64; 3]> = (0..45 * 45)
        .map(|i| [(i as f64).cos(), 0.5, (i % 3) as f64])
        .collect();
    let mut s = Solve3Scratch::default();
    let (mut best, mut portable) = (b.clone(), b.clone());
    f.solve3_with(v, &mut best, &mut s, super::super::sweeps::Isa::Best);
    f.solve3_with(
        v,
        &mut portable,
        &mut s,
        super::super::sweeps::Isa::Portable,
    );
    for (a, p) in best.iter().zip(&portable) {
        for q in 0..3 {
            assert!((a[q] - p[q]).abs() <= 1e-12 * (1.0 + p[q].abs()));
        }
    }
}

#[test]
fn single_precision_storage_is_within_rounding_of_double() {
    let side = 60;
    let mut f = Factor::new(&grid_matrix(side)).unwrap();
    let b: Vec<[f64; 3]> = (0..side * side)
        .map(|i| [(i as f64 * 0.1).sin(), 1.0, (i % 5) as f64])
        .collect();
    let mut s = Solve3Scratch::default();
    let mut exact = b.clone();
    f.solve3(&mut exact, &mut s);
    let bytes = f.bytes();
    assert!(f.narrow_to_single(), "factors are supernodal");
    assert!(f.is_single() && f.bytes() < bytes);
    let mut rounded = b.clone();
    f.solve3(&mut rounded, &mut s);
    assert!(!f.solve3_faer(&mut rounded.clone(), &mut s));
    let (mut num, mut den) = (0.0, 0.0);
    for (a, e) in rounded.iter().zip(&exact) {
        for q in 0..3 {
            num += (a[q] - e[q]).powi(2);
            den += e[q].powi(2);
        }
    }
    let rel = (num / den).sqrt();
    assert!(rel > 0.0 && rel < 1e-5, "relative difference {rel}");
}

#[test]
fn indefinite_matrix_is_refused() {
    let mut t = TriMat::new((2, 2));
    t.add_triplet(0, 0, 1.0);
    t.add_triplet(0, 1, 2.0);
    t.add_triplet(1, 1, 1.0);
    assert_eq!(
        Factor::new(&t.to_csc()).unwrap_err(),
        FactorError::NotPositiveDefinite
    );
}
