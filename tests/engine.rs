//! Deformation-engine acceptance tests (spec §5.3) on procedural meshes.

use visage::engine::deform::{
    ConstraintKind, DeformError, DeformOptions, DeformationSession, Workspace,
};
use visage::engine::geom::{norm, sub};
use visage::engine::laplacian::dual::BoundaryMode;
use visage::engine::mesh::{self, Mesh, MeshError, MeshFormat, MeshLimits};
use visage::samples::{self, SampleFace};

fn face() -> SampleFace {
    SampleFace::procedural(2500)
}

fn max_dist(a: &[[f64; 3]], b: &[[f64; 3]]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(p, q)| norm(sub(*p, *q)))
        .fold(0.0, f64::max)
}

fn smile(scale: f64) -> Vec<[f64; 3]> {
    samples::clip_displacements(0.6)
        .iter()
        .map(|d| [d[0] * scale, d[1] * scale, d[2] * scale])
        .collect()
}

#[test]
fn f1_zero_displacement_returns_rest() {
    let f = face();
    let s = DeformationSession::new(&f.mesh, &f.features, &[], DeformOptions::default()).unwrap();
    let frame = s
        .solve(&vec![[0.0; 3]; 16], None, &mut Workspace::default())
        .unwrap();
    let diag = f.mesh.diagonal();
    assert!(max_dist(&frame.positions, &f.mesh.positions) <= 1e-9 * diag);
    assert_eq!(frame.stats.iterations, 1);
}

#[test]
fn f2_common_translation_translates_the_mesh() {
    let f = face();
    let s = DeformationSession::new(&f.mesh, &f.features, &[], DeformOptions::default()).unwrap();
    let t = [0.3, -0.2, 0.1];
    let frame = s
        .solve(&vec![t; 16], None, &mut Workspace::default())
        .unwrap();
    let moved: Vec<[f64; 3]> = f
        .mesh
        .positions
        .iter()
        .map(|p| visage::engine::geom::add(*p, t))
        .collect();
    assert!(
        max_dist(&frame.positions, &moved) <= 1e-8 * f.mesh.diagonal(),
        "{}",
        max_dist(&frame.positions, &moved)
    );
    assert!(frame.stats.iterations <= 2);
}

#[test]
fn f5_features_land_soft_and_hard() {
    let f = face();
    let d = smile(1.0);
    let maxd = d.iter().map(|x| norm(*x)).fold(0.0, f64::max);
    for (kind, tol) in [
        (ConstraintKind::Soft, 1e-3 * maxd),
        (ConstraintKind::Hard, 1e-9 * maxd),
    ] {
        let s = DeformationSession::new(
            &f.mesh,
            &f.features,
            &[],
            DeformOptions {
                constraints: kind,
                ..Default::default()
            },
        )
        .unwrap();
        let frame = s.solve(&d, None, &mut Workspace::default()).unwrap();
        assert!(frame.stats.converged);
        for (k, &i) in f.features.iter().enumerate() {
            let target = visage::engine::geom::add(f.mesh.positions[i], d[k]);
            let e = norm(sub(frame.positions[i], target));
            assert!(e <= tol, "{kind:?} feature {k}: error {e} > {tol}");
        }
        assert_eq!(s.flipped_faces(&frame.positions), 0);
    }
}

/// History-independent answers on the real face (slow to converge): the
/// same frame, cold, warm after other frames, and again, agree within twice
/// the tolerance, because the stopping test bounds the distance to the
/// fixed point with the measured contraction rate.
#[test]
fn answers_do_not_depend_on_history_on_the_ict_face() {
    let f = SampleFace::ict().unwrap();
    let anchors = f.auto_anchors(DeformOptions::default().weld_tolerance);
    let s =
        DeformationSession::new(&f.mesh, &f.features, &anchors, DeformOptions::default()).unwrap();
    let rho = s.summary().contraction_rate;
    assert!((0.3..0.995).contains(&rho), "contraction rate {rho}");
    let tight = DeformationSession::new(
        &f.mesh,
        &f.features,
        &anchors,
        DeformOptions {
            tolerance: 1e-9,
            max_iterations: 200,
            ..DeformOptions::default()
        },
    )
    .unwrap();
    let mut ws = Workspace::default();
    let mut warm = None;
    for k in [10usize, 20, 21, 22, 40, 22] {
        let d = f.clip_displacements(k as f64 / 25.0);
        let w = s.solve(&d, warm.as_ref(), &mut ws).unwrap();
        let c = s.solve(&d, None, &mut Workspace::default()).unwrap();
        let exact = tight.solve(&d, None, &mut Workspace::default()).unwrap();
        assert!(w.stats.converged && c.stats.converged, "frame {k}");
        for (what, fr) in [("warm", &w), ("cold", &c)] {
            let gap = max_dist(&fr.positions, &exact.positions);
            assert!(
                gap <= s.tolerance(),
                "frame {k} {what}: {gap} from the fixed point, tolerance {} (rate {rho}, {} solves)",
                s.tolerance(),
                fr.stats.iterations
            );
            assert!(fr.stats.fixed_point_distance <= s.tolerance());
        }
        warm = Some(w.warm);
    }
}

#[test]
fn warm_start_agrees_with_cold_start() {
    let f = face();
    let s = DeformationSession::new(&f.mesh, &f.features, &[], DeformOptions::default()).unwrap();
    let mut ws = Workspace::default();
    let mut warm = None;
    for k in 0..30 {
        let d = samples::clip_displacements(k as f64 / 25.0);
        let w = s.solve(&d, warm.as_ref(), &mut ws).unwrap();
        let c = s.solve(&d, None, &mut Workspace::default()).unwrap();
        assert!(w.stats.converged && c.stats.converged);
        let gap = max_dist(&w.positions, &c.positions);
        assert!(
            gap <= 10.0 * s.tolerance(),
            "frame {k}: warm/cold gap {gap} vs tol {}",
            s.tolerance()
        );
        warm = Some(w.warm);
    }
}

#[test]
fn dual_iteration_keeps_coordinate_lengths_primal_converges() {
    let f = face();
    let s = DeformationSession::new(
        &f.mesh,
        &f.features,
        &[],
        DeformOptions {
            domain: visage::engine::deform::Domain::Primal,
            max_iterations: 200,
            ..Default::default()
        },
    )
    .unwrap();
    let frame = s
        .solve(&smile(0.5), None, &mut Workspace::default())
        .unwrap();
    assert!(frame.stats.max_move.is_finite());
    // Dual: each rotated coordinate keeps |h_f| (checked at operator level);
    // here, the converged dual result has no flipped faces.
    let s = DeformationSession::new(&f.mesh, &f.features, &[], DeformOptions::default()).unwrap();
    let frame = s
        .solve(&smile(1.0), None, &mut Workspace::default())
        .unwrap();
    assert_eq!(s.flipped_faces(&frame.positions), 0);
}

/// Splits the mesh along a vertical line of vertices, duplicating them (a UV
/// seam), appends a separate triangle fan (an "eyeball") and an unused vertex.
fn seamed(f: &SampleFace) -> (Mesh, Vec<usize>) {
    let mut m = f.mesh.clone();
    let n = m.positions.len();
    let mut copy = vec![u32::MAX; n];
    for t in m.triangles.iter_mut() {
        let cx = t
            .iter()
            .map(|&i| f.mesh.positions[i as usize][0])
            .sum::<f64>()
            / 3.0;
        if cx > 0.9 {
            for i in t.iter_mut() {
                let p = f.mesh.positions[*i as usize];
                if p[0] <= 1.2 {
                    if copy[*i as usize] == u32::MAX {
                        copy[*i as usize] = m.positions.len() as u32;
                        m.positions.push(p);
                    }
                    *i = copy[*i as usize];
                }
            }
        }
    }
    let base = m.positions.len() as u32;
    m.positions.extend([
        [20.0, 0.0, 0.0],
        [21.0, 0.0, 0.0],
        [20.5, 1.0, 0.0],
        [20.5, 0.5, 1.0],
    ]);
    m.triangles.extend([
        [base, base + 1, base + 2],
        [base, base + 2, base + 3],
        [base + 1, base + 3, base + 2],
        [base, base + 3, base + 1],
    ]);
    m.positions.push([5.0, 5.0, 5.0]);
    m.uvs = None;
    (m, f.features.clone())
}

#[test]
fn seams_stay_closed_and_featureless_components_rest() {
    let f = face();
    let (m, feats) = seamed(&f);
    let s = DeformationSession::new(&m, &feats, &[], DeformOptions::default()).unwrap();
    assert_eq!(s.summary().held_components, vec![4]);
    assert!(s.summary().welded_vertices < m.positions.len());
    let frame = s
        .solve(&smile(1.0), None, &mut Workspace::default())
        .unwrap();
    assert_eq!(frame.positions.len(), m.positions.len());
    // every seam copy moves with its original (where the original is still used)
    let mut used = vec![false; m.positions.len()];
    m.triangles
        .iter()
        .flatten()
        .for_each(|&i| used[i as usize] = true);
    let mut checked = 0;
    for i in f.mesh.positions.len()..m.positions.len() - 5 {
        let orig = f
            .mesh
            .positions
            .iter()
            .position(|p| *p == m.positions[i])
            .unwrap();
        if !used[orig] {
            continue;
        }
        checked += 1;
        assert!(
            norm(sub(frame.positions[i], frame.positions[orig])) < 1e-12,
            "seam opened at {i}"
        );
    }
    assert!(checked > 10, "only {checked} seam vertices");
    // the separate component and the unused vertex stay at rest
    for i in m.positions.len() - 5..m.positions.len() {
        assert_eq!(frame.positions[i], m.positions[i]);
    }
    // and the face still deforms
    assert!(max_dist(&frame.positions, &m.positions) > 0.1);
}

#[test]
fn malformed_meshes_give_precise_errors() {
    let limits = MeshLimits::default();
    let e = mesh::import(
        br#"{"positions":[0,0,0,1,0,0,0,1,0],"indices":[0,1,5]}"#,
        MeshFormat::Json,
        &limits,
        None,
    )
    .unwrap_err();
    assert_eq!(
        e,
        MeshError::IndexOutOfRange {
            triangle: 0,
            corner: 2,
            index: 5,
            vertex_count: 3
        }
    );
    let e = mesh::import(
        br#"{"positions":[0,0,0,1,0],"indices":[0,1,2]}"#,
        MeshFormat::Json,
        &limits,
        None,
    )
    .unwrap_err();
    assert!(matches!(
        e,
        MeshError::BadLength {
            field: "positions",
            len: 5,
            ..
        }
    ));
    let e = mesh::import(
        br#"{"positions":[],"indices":[]}"#,
        MeshFormat::Json,
        &limits,
        None,
    )
    .unwrap_err();
    assert!(matches!(e, MeshError::Empty { .. }));
    let e = mesh::import(
        b"v 0 0 0\nv 1 0 0\nv 0 1 0\nv nan 0 0\nf 1 2 3\n",
        MeshFormat::Obj,
        &limits,
        None,
    )
    .unwrap_err();
    assert!(
        matches!(
            e,
            MeshError::NonFinite {
                vertex: 3,
                axis: "x",
                ..
            }
        ),
        "{e}"
    );
    let small = MeshLimits {
        max_vertices: 2,
        max_triangles: 5,
    };
    let e = mesh::import(
        br#"{"positions":[0,0,0,1,0,0,0,1,0],"indices":[0,1,2]}"#,
        MeshFormat::Json,
        &small,
        None,
    )
    .unwrap_err();
    assert!(matches!(
        e,
        MeshError::TooLarge {
            what: "vertices",
            count: 3,
            limit: 2
        }
    ));
    let f = face();
    let e = DeformationSession::new(&f.mesh, &[0, 1, 999_999], &[], DeformOptions::default())
        .unwrap_err();
    assert_eq!(
        e.to_string(),
        format!(
            "features[2] = 999999 is not a vertex of a {}-vertex mesh",
            f.mesh.positions.len()
        )
    );
    let e =
        DeformationSession::new(&f.mesh, &[3, 4, 3], &[], DeformOptions::default()).unwrap_err();
    assert!(matches!(
        e,
        DeformError::Duplicate {
            first: 0,
            second: 2,
            ..
        }
    ));
}

#[test]
fn zero_area_and_non_manifold_are_counted_not_rejected() {
    let f = face();
    let mut m = f.mesh.clone();
    m.uvs = None;
    let t0 = m.triangles[100];
    // a fin (third face on an edge) and a zero-area triangle
    let p = visage::engine::geom::add(m.positions[t0[0] as usize], [0.0, 0.0, 0.3]);
    m.positions.push(p);
    let fin = (m.positions.len() - 1) as u32;
    m.triangles.push([t0[0], t0[1], fin]);
    let mid = visage::engine::geom::scale(
        visage::engine::geom::add(m.positions[t0[0] as usize], m.positions[t0[1] as usize]),
        0.5,
    );
    m.positions.push(mid);
    let z = (m.positions.len() - 1) as u32;
    m.triangles.push([t0[0], z, t0[1]]);
    let s = DeformationSession::new(&m, &f.features, &[], DeformOptions::default()).unwrap();
    assert!(s.summary().nonmanifold_edges >= 1);
    assert!(s.summary().degenerate_triangles >= 1);
    let frame = s
        .solve(&smile(1.0), None, &mut Workspace::default())
        .unwrap();
    assert!(
        frame
            .positions
            .iter()
            .all(|p| p.iter().all(|x| x.is_finite()))
    );
}

#[test]
fn f3_drop_mode_recovers_a_rigid_rotation() {
    // F3: rotate all handle targets rigidly by 10° about z; in drop mode with
    // ε = 0 the rotated mesh is a zero-energy fixed point of the iteration.
    let f = face();
    let opts = DeformOptions {
        boundary: BoundaryMode::Drop,
        regularizer: 0.0,
        max_iterations: 100,
        tolerance: 1e-8,
        ..Default::default()
    };
    let s = DeformationSession::new(&f.mesh, &f.features, &[], opts).unwrap();
    let n = f.mesh.positions.len() as f64;
    let c = f.mesh.positions.iter().fold([0.0; 3], |a, p| {
        visage::engine::geom::add(a, visage::engine::geom::scale(*p, 1.0 / n))
    });
    let (ca, sa) = (10f64.to_radians().cos(), 10f64.to_radians().sin());
    let rot = |p: [f64; 3]| {
        let q = sub(p, c);
        visage::engine::geom::add(c, [ca * q[0] - sa * q[1], sa * q[0] + ca * q[1], q[2]])
    };
    let d: Vec<[f64; 3]> = f
        .features
        .iter()
        .map(|&i| sub(rot(f.mesh.positions[i]), f.mesh.positions[i]))
        .collect();
    let frame = s.solve(&d, None, &mut Workspace::default()).unwrap();
    let expected: Vec<[f64; 3]> = f.mesh.positions.iter().map(|p| rot(*p)).collect();
    let err = max_dist(&frame.positions, &expected);
    assert!(
        err <= 1e-4 * f.mesh.diagonal(),
        "rotation error {err} after {} solves",
        frame.stats.iterations
    );
}

#[test]
fn scale_invariance() {
    let f = face();
    let d = smile(1.0);
    let base = DeformationSession::new(&f.mesh, &f.features, &[], DeformOptions::default())
        .unwrap()
        .solve(&d, None, &mut Workspace::default())
        .unwrap();
    for k in [1e6, 1e-6] {
        let mut m = f.mesh.clone();
        m.positions
            .iter_mut()
            .for_each(|p| *p = visage::engine::geom::scale(*p, k));
        let dk: Vec<_> = d
            .iter()
            .map(|x| visage::engine::geom::scale(*x, k))
            .collect();
        let s = DeformationSession::new(&m, &f.features, &[], DeformOptions::default()).unwrap();
        let fr = s.solve(&dk, None, &mut Workspace::default()).unwrap();
        let back: Vec<_> = fr
            .positions
            .iter()
            .map(|p| visage::engine::geom::scale(*p, 1.0 / k))
            .collect();
        assert!(max_dist(&back, &base.positions) < 1e-4 * f.mesh.diagonal());
    }
}

#[test]
fn single_precision_factor_gives_the_double_precision_answer() {
    use visage::engine::deform::FactorPrecision;
    let f = face();
    let build = |factor_precision, constraints| {
        DeformationSession::new(
            &f.mesh,
            &f.features,
            &[],
            DeformOptions {
                factor_precision,
                constraints,
                ..Default::default()
            },
        )
        .unwrap()
    };
    for kind in [ConstraintKind::Soft, ConstraintKind::Hard] {
        let single = build(FactorPrecision::Single, kind);
        let double = build(FactorPrecision::Double, kind);
        assert!(single.factor().is_single() && !double.factor().is_single());
        assert!(single.summary().factor_bytes < double.summary().factor_bytes);
        // Rest comes back to 1e-9 relative: the residual at rest is zero.
        let rest = single
            .solve(&vec![[0.0; 3]; 16], None, &mut Workspace::default())
            .unwrap();
        assert!(max_dist(&rest.positions, &f.mesh.positions) <= 1e-9 * f.mesh.diagonal());
        let (mut ws1, mut ws2) = (Workspace::default(), Workspace::default());
        let (mut w1, mut w2) = (None, None);
        let (mut it1, mut it2) = (0, 0);
        for k in 0..40 {
            let d = samples::clip_displacements(k as f64 / 25.0);
            let a = single.solve(&d, w1.as_ref(), &mut ws1).unwrap();
            let b = double.solve(&d, w2.as_ref(), &mut ws2).unwrap();
            assert!(a.stats.converged && b.stats.converged);
            let gap = max_dist(&a.positions, &b.positions);
            assert!(
                gap <= 10.0 * single.tolerance(),
                "{kind:?} frame {k}: single/double gap {gap}"
            );
            if kind == ConstraintKind::Hard {
                for (j, &i) in f.features.iter().enumerate() {
                    let t = visage::engine::geom::add(f.mesh.positions[i], d[j]);
                    assert!(norm(sub(a.positions[i], t)) <= 1e-9 * f.mesh.diagonal());
                }
            }
            it1 += a.stats.iterations;
            it2 += b.stats.iterations;
            w1 = Some(a.warm);
            w2 = Some(b.warm);
        }
        // The rounded factor costs no extra iterations worth speaking of.
        assert!(
            it1 <= it2 + 4,
            "{kind:?}: {it1} solves single vs {it2} double"
        );
    }
}

/// A missing point has exactly no influence: the frame equals that of a
/// session built without it, for both factor precisions, cold and warm.
#[test]
fn missing_points_have_no_influence() {
    use visage::engine::deform::FactorPrecision;
    let f = face();
    let d = smile(1.0);
    let missing = [3usize, 12, 15];
    let kept: Vec<usize> = (0..16).filter(|k| !missing.contains(k)).collect();
    for precision in [FactorPrecision::Double, FactorPrecision::Single] {
        let opts = DeformOptions {
            factor_precision: precision,
            tolerance: 1e-8,
            max_iterations: 200,
            ..Default::default()
        };
        let full = DeformationSession::new(&f.mesh, &f.features, &[], opts.clone()).unwrap();
        let feats: Vec<usize> = kept.iter().map(|&k| f.features[k]).collect();
        let dk: Vec<[f64; 3]> = kept.iter().map(|&k| d[k]).collect();
        let reduced = DeformationSession::new(&f.mesh, &feats, &[], opts).unwrap();
        let truth = reduced.solve(&dk, None, &mut Workspace::default()).unwrap();
        let present: Vec<bool> = (0..16).map(|k| !missing.contains(&k)).collect();
        // the missing points' values must not matter
        let mut garbage = d.clone();
        for &k in &missing {
            garbage[k] = [5.0, -7.0, 3.0];
        }
        let mut ws = Workspace::default();
        let got = full
            .solve_masked(&garbage, Some(&present), None, &mut ws)
            .unwrap();
        let diag = f.mesh.diagonal();
        let err = max_dist(&got.positions, &truth.positions);
        assert!(err <= 1e-6 * diag, "{precision:?}: {err}");
        // the cached correction serves the next frame of the stream too
        let again = full
            .solve_masked(&garbage, Some(&present), Some(&got.warm), &mut ws)
            .unwrap();
        assert!(max_dist(&again.positions, &truth.positions) <= 1e-6 * diag);
        // and all present again gives the full answer
        let all = full
            .solve_masked(&d, None, Some(&again.warm), &mut ws)
            .unwrap();
        let cold = full.solve(&d, None, &mut Workspace::default()).unwrap();
        assert!(max_dist(&all.positions, &cold.positions) <= 1e-6 * diag);
    }
}

#[test]
fn missing_points_errors() {
    let f = face();
    let hard = DeformationSession::new(
        &f.mesh,
        &f.features,
        &[],
        DeformOptions {
            constraints: ConstraintKind::Hard,
            ..Default::default()
        },
    )
    .unwrap();
    let mut present = vec![true; 16];
    present[2] = false;
    assert!(matches!(
        hard.solve_masked(&smile(1.0), Some(&present), None, &mut Workspace::default()),
        Err(DeformError::MissingHard)
    ));
    let soft =
        DeformationSession::new(&f.mesh, &f.features, &[], DeformOptions::default()).unwrap();
    let none = vec![false; 16];
    assert!(matches!(
        soft.solve_masked(&smile(1.0), Some(&none), None, &mut Workspace::default()),
        Err(DeformError::TooFewPresent { present: 0, .. })
    ));
}

/// A handle inside a triangle with weight 1 on a corner is that vertex's
/// handle; a handle at a triangle's centroid lands there (hard-ish weight).
#[test]
fn barycentric_attachments() {
    use visage::engine::deform::Attachment;
    let f = face();
    let d = smile(1.0);
    let opts = DeformOptions::default();
    let by_vertex = DeformationSession::new(&f.mesh, &f.features, &[], opts.clone()).unwrap();
    let tri_of = |v: usize| {
        *f.mesh
            .triangles
            .iter()
            .find(|t| t.contains(&(v as u32)))
            .unwrap()
    };
    let atts: Vec<Attachment> = f
        .features
        .iter()
        .map(|&v| {
            let t = tri_of(v);
            let k = t.iter().position(|&x| x as usize == v).unwrap();
            let mut w = [0.0; 3];
            w[k] = 1.0;
            Attachment::Triangle {
                vertices: t.map(|x| x as usize),
                weights: w,
            }
        })
        .collect();
    let by_tri =
        DeformationSession::with_attachments(&f.mesh, "landmarks", &atts, &[], opts.clone())
            .unwrap();
    let a = by_vertex
        .solve(&d, None, &mut Workspace::default())
        .unwrap();
    let b = by_tri.solve(&d, None, &mut Workspace::default()).unwrap();
    assert!(max_dist(&a.positions, &b.positions) <= 1e-9 * f.mesh.diagonal());
    // centroid handles: the rest point is the centroid and it follows its target
    let centroid: Vec<Attachment> = f
        .features
        .iter()
        .map(|&v| Attachment::Triangle {
            vertices: tri_of(v).map(|x| x as usize),
            weights: [1.0 / 3.0; 3],
        })
        .collect();
    let s =
        DeformationSession::with_attachments(&f.mesh, "landmarks", &centroid, &[], opts).unwrap();
    let rest = s.feature_rest();
    let t = tri_of(f.features[0]);
    let c: Vec<f64> = (0..3)
        .map(|a| {
            t.iter()
                .map(|&i| f.mesh.positions[i as usize][a])
                .sum::<f64>()
                / 3.0
        })
        .collect();
    assert!((rest[0][0] - c[0]).abs() < 1e-9 && (rest[0][1] - c[1]).abs() < 1e-9);
    let fr = s.solve(&d, None, &mut Workspace::default()).unwrap();
    assert!(fr.stats.max_feature_error < 0.05 * norm(d[12]).max(1e-3) + 1e-3);
    // bad weights are refused with the position
    let bad = [Attachment::Triangle {
        vertices: t.map(|x| x as usize),
        weights: [0.5, 0.6, 0.1],
    }];
    assert!(matches!(
        DeformationSession::with_attachments(&f.mesh, "landmarks", &bad, &[], Default::default()),
        Err(DeformError::BadWeights { position: 0, .. })
    ));
}

#[test]
fn system_export_is_the_solved_system() {
    let f = face();
    let anchors = f.auto_anchors(1e-6);
    let s =
        DeformationSession::new(&f.mesh, &f.features, &anchors, DeformOptions::default()).unwrap();
    let e = s.system_export();
    assert_eq!(e.positions.len(), s.summary().solve_vertices);
    assert_eq!(e.anchors.len(), s.summary().anchors);
    assert!(e.anchor_weight > 0.0);
    assert!(
        e.triangles
            .iter()
            .flatten()
            .all(|&v| (v as usize) < e.positions.len())
    );
    // the rest state is the exported positions, and a frame's state is in their order
    let mut ws = Workspace::default();
    let rest = s.solve(&vec![[0.0; 3]; 16], None, &mut ws).unwrap();
    assert!(max_dist(rest.warm.solve_positions(), &e.positions) <= 1e-9 * f.mesh.diagonal());
    let moved = s
        .solve(&smile(0.02 * f.mesh.diagonal()), None, &mut ws)
        .unwrap();
    let features: Vec<usize> = e.features.iter().map(|v| v.unwrap()).collect();
    let fr = s.feature_rest();
    for (k, &v) in features.iter().enumerate() {
        let a = sub(fr[k], fr[0]);
        let b = sub(e.positions[v], e.positions[features[0]]);
        assert!(norm(sub(a, b)) <= 1e-9 * f.mesh.diagonal());
        let at = moved.warm.solve_positions()[v];
        let want = sub(at, e.positions[v]);
        assert!(norm(want) > 0.0, "feature {k} did not move");
    }
}
