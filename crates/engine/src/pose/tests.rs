//! Tests of `pose/mod.rs`.

use super::*;
use proptest::prelude::*;

/// The weighted median by sorting, as the definition reads.
fn weighted_median_sorted(v: &[f64], w: &[f64]) -> f64 {
    let mut idx: Vec<usize> = (0..v.len()).filter(|&i| w[i] > 0.0).collect();
    idx.sort_by(|&a, &b| v[a].total_cmp(&v[b]));
    let total: f64 = idx.iter().map(|&i| w[i]).sum();
    let mut acc = 0.0;
    for &i in &idx {
        acc += w[i];
        if acc >= 0.5 * total {
            return v[i];
        }
    }
    0.0
}

proptest! {
    // integer weights keep every partial sum exact, so both orders of
    // summation agree on where half the total is reached
    #[test]
    fn the_weighted_quickselect_is_the_sorted_weighted_median(
        pairs in proptest::collection::vec((-50i32..50, 0u8..4), 0..200)
    ) {
        let v: Vec<f64> = pairs.iter().map(|p| f64::from(p.0) * 0.25).collect();
        let w: Vec<f64> = pairs.iter().map(|p| f64::from(p.1)).collect();
        prop_assert_eq!(weighted_median(&v, &w), weighted_median_sorted(&v, &w));
    }
}

fn model() -> Vec<[f64; 3]> {
    // a face-like point set: eyes, nose, mouth, brows (mesh units)
    vec![
        [-4.0, 3.0, 0.0],
        [-1.5, 3.2, 0.8],
        [1.5, 3.2, 0.8],
        [4.0, 3.0, 0.0],
        [-3.5, 1.5, 0.3],
        [-1.2, 1.4, 0.6],
        [1.2, 1.4, 0.6],
        [3.5, 1.5, 0.3],
        [0.0, -1.0, 3.0],
        [-1.0, -1.6, 1.6],
        [1.0, -1.6, 1.6],
        [0.0, -2.0, 1.9],
        [-2.2, -3.8, 0.9],
        [2.2, -3.8, 0.9],
        [0.0, -3.2, 1.6],
        [0.0, -4.6, 1.4],
    ]
}

fn rot(yaw: f64, pitch: f64, roll: f64) -> Rotation3<f64> {
    Rotation3::from_euler_angles(pitch.to_radians(), yaw.to_radians(), roll.to_radians())
}

fn fit_weak(m: &[[f64; 3]], img: &[[f64; 2]]) -> PoseFit {
    fit_2d(
        m,
        img,
        &vec![1.0; m.len()],
        Projection::Weak,
        &FitSettings::default(),
    )
    .unwrap()
}

fn degrees_between(a: &Pose, b: &Pose) -> f64 {
    rotation_angle(&(a.rotation.inverse() * b.rotation)).to_degrees()
}

#[test]
fn weak_fit_recovers_a_known_pose() {
    let m = model();
    let truth = Pose {
        rotation: rot(25.0, -12.0, 8.0),
        scale: 11.0,
        translation: Vector3::new(320.0, 240.0, 0.0),
    };
    let img: Vec<[f64; 2]> = m
        .iter()
        .map(|&x| project(&truth, Projection::Weak, x))
        .collect();
    let fit = fit_weak(&m, &img);
    let err = degrees_between(&fit.pose, &truth);
    assert!(err < 1e-6, "{err}");
    assert!((fit.pose.scale - 11.0).abs() < 1e-6);
    assert!(fit.rms_px < 1e-6);
}

#[test]
fn perspective_fit_recovers_a_known_pose() {
    let m = model();
    let proj = Projection::Perspective {
        focal_px: 1400.0,
        center: [320.0, 240.0],
    };
    let truth = Pose {
        rotation: rot(-20.0, 15.0, -10.0),
        scale: 0.0,
        translation: Vector3::new(2.0, -1.0, -60.0),
    };
    let img: Vec<[f64; 2]> = m.iter().map(|&x| project(&truth, proj, x)).collect();
    let fit = fit_2d(&m, &img, &vec![1.0; m.len()], proj, &FitSettings::default()).unwrap();
    let err = (fit.pose.rotation.inverse() * truth.rotation)
        .angle()
        .to_degrees();
    assert!(err < 1e-4, "{err}");
    assert!((fit.pose.translation - truth.translation).norm() < 1e-3);
}

#[test]
fn robust_fit_ignores_moving_points() {
    let m = model();
    let truth = Pose {
        rotation: rot(15.0, 5.0, -5.0),
        scale: 10.0,
        translation: Vector3::new(300.0, 200.0, 0.0),
    };
    let mut img: Vec<[f64; 2]> = m
        .iter()
        .map(|&x| project(&truth, Projection::Weak, x))
        .collect();
    // an open mouth and a raised brow
    img[15][1] += 25.0;
    img[12][0] -= 8.0;
    img[13][0] += 8.0;
    img[0][1] -= 10.0;
    let fit = fit_weak(&m, &img);
    let err = degrees_between(&fit.pose, &truth);
    assert!(err < 1.0, "{err}");
    assert!(fit.robust[15] < 0.2);
}

#[test]
fn fit_3d_and_displacements() {
    let m = model();
    let truth = Pose {
        rotation: rot(30.0, -10.0, 12.0),
        scale: 9.0,
        translation: Vector3::new(300.0, -200.0, 40.0),
    };
    let mut pts: Vec<[f64; 3]> = m
        .iter()
        .map(|&x| {
            let y = truth.scale * (truth.rotation * Vector3::from(x)) + truth.translation;
            [y.x, -y.y, -y.z]
        })
        .collect();
    let fit = fit_3d(&m, &pts, &vec![1.0; m.len()], &FitSettings::default()).unwrap();
    let a = rotation_angle(&(fit.pose.rotation.inverse() * truth.rotation));
    assert!(a < 1e-6, "{a} {} {}", fit.pose.scale, fit.pose.translation);
    // move point 15 down by 1 mesh unit in the head frame
    let y = truth.scale * (truth.rotation * (Vector3::from(m[15]) + Vector3::new(0.0, -1.0, 0.0)))
        + truth.translation;
    pts[15] = [y.x, -y.y, -y.z];
    let d = head_displacement_3d(&fit.pose, m[15], pts[15]);
    assert!((d[1] + 1.0).abs() < 1e-9 && d[0].abs() < 1e-9);
    // and in 2D
    let mut moved = m[3];
    moved[0] += 0.5;
    let u = project(&truth, Projection::Weak, moved);
    let d2 = head_displacement(&truth, Projection::Weak, m[3], u);
    assert!((d2[0] - 0.5).abs() < 1e-9 && d2[1].abs() < 1e-9);
}

#[test]
fn too_few_points() {
    let m = model();
    let img = vec![[0.0, 0.0]; m.len()];
    let mut prior = vec![0.0; m.len()];
    prior[0] = 1.0;
    assert!(matches!(
        fit_2d(&m, &img, &prior, Projection::Weak, &FitSettings::default()),
        Err(PoseError::TooFewPoints(1))
    ));
}
