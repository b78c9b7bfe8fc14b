//! The built-in samples: a real face (ICT-FaceKit's neutral face, MIT) and
//! a procedural face of any resolution, each with its 16 features, a sample
//! camera, a skin texture and a scripted expression clip (optionally with
//! head motion).
//!
//! * `{"sample": "face"}` is [`SampleFace::ict`]: 11,248 vertices, the face
//!   and head of ICT-FaceKit's generic neutral mesh, triangulated, with
//!   eye openings and a mouth slit (`assets/ict-facekit/`, with its notice).
//!   Units are about cm, y up, looking down +Z.
//! * `{"sample": "procedural", "vertices": N}` is [`SampleFace::procedural`]:
//!   a height field over an ellipse (mesh units ≈ cm, y up, looking down +Z):
//!   a dome with eye sockets, a brow ridge, a nose with alae, lips and a
//!   mouth slit (the lower lip's vertices are copies of the upper lip's,
//!   slightly below, so the slit opens). The triangulation is a jittered
//!   grid with random diagonals: irregular, so the dual operator is not
//!   3-colourable (spec §2.1). Resolution is configurable for benchmarks.
//!
//! Feature order (R = the subject's right = mesh −X): brow R outer, brow R
//! inner, brow L inner, brow L outer, eye R outer, eye R inner, eye L inner,
//! eye L outer, nose tip, nose R ala, nose L ala, subnasale, mouth R corner,
//! mouth L corner, upper lip centre, lower lip centre (on the outer lip
//! contour, iBUG points 51 and 57). Mouth corners are features 12 and 13.
//!
//! The skin ([`Skin`]) is placed from the features, so both faces get dark
//! eyes, brows, nostrils, lips and mouth corners where their features are,
//! over a freckle-scale texture that gives every tracking window structure.

pub mod rigged;
pub mod tracking;

/// A real face photo for the face-detection endpoints: a 320×240 crop of NASA's public-domain
/// portrait of astronaut Eileen Collins (`assets/photo/`, with its notice), PNG.
pub const PHOTO_PNG: &[u8] = include_bytes!("../../assets/photo/astronaut.png");

use crate::engine::mesh::Mesh;
use crate::output::render::OrthoCamera;

/// Pixels per mesh unit of the sample camera.
pub const PIXELS_PER_UNIT: f64 = 20.0;
/// Sample image width, pixels.
pub const IMAGE_WIDTH: u32 = 640;
/// Sample image height, pixels.
pub const IMAGE_HEIGHT: u32 = 480;
/// Positions of the mouth corners within the feature list.
pub const MOUTH_CORNERS: [usize; 2] = [12, 13];
/// Names of the 16 features, in order.
pub const FEATURE_NAMES: [&str; 16] = [
    "brow_r_outer",
    "brow_r_inner",
    "brow_l_inner",
    "brow_l_outer",
    "eye_r_outer",
    "eye_r_inner",
    "eye_l_inner",
    "eye_l_outer",
    "nose_tip",
    "nose_r_ala",
    "nose_l_ala",
    "subnasale",
    "mouth_r_corner",
    "mouth_l_corner",
    "upper_lip",
    "lower_lip",
];

/// The ICT-FaceKit face (OBJ text), compiled in.
pub const ICT_FACE_OBJ: &str = include_str!("../../assets/ict-facekit/face_neutral_tri.obj");
/// The 16 features on the ICT face (vertex ids, in [`FEATURE_NAMES`] order).
pub const ICT_FEATURES: [usize; 16] = [
    268, 1401, 3615, 2509, 1507, 1528, 3742, 3721, 4857, 1140, 3360, 1147, 5708, 6213, 0, 5518,
];

/// Mouth width the scripted clip's displacements are written for, mesh units.
const CLIP_MOUTH_WIDTH: f64 = 2.0 * crate::engine::mesh::procedural::MOUTH_HALF_WIDTH;

/// Which built-in sample face.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum SampleKind {
    /// The ICT-FaceKit face, `{"sample": "face"}`.
    Face,
    /// The procedural face, `{"sample": "procedural"}`.
    Procedural,
}

impl SampleKind {
    /// Parses a sample name (`face`, `procedural`).
    pub fn parse(name: &str) -> Option<SampleKind> {
        match name {
            "face" => Some(SampleKind::Face),
            "procedural" => Some(SampleKind::Procedural),
            _ => None,
        }
    }

    /// The sample's name in the API.
    pub fn name(self) -> &'static str {
        match self {
            SampleKind::Face => "face",
            SampleKind::Procedural => "procedural",
        }
    }
}

/// A generated or built-in face.
#[derive(Debug, Clone)]
pub struct SampleFace {
    /// Which sample this is.
    pub kind: SampleKind,
    /// The mesh (with UVs from the orthographic front projection for the
    /// procedural face; the ICT face carries none).
    pub mesh: Mesh,
    /// The 16 feature vertex indices.
    pub features: Vec<usize>,
    /// The features on the neutral sample image, pixels (y down).
    pub reference_points: Vec<[f64; 2]>,
    /// The camera of the sample images.
    pub camera: OrthoCamera,
    /// The skin texture, placed from the features.
    pub skin: Skin,
}

impl SampleFace {
    /// Builds the procedural face with about `target_vertices` vertices (at
    /// least ~500).
    pub fn procedural(target_vertices: usize) -> SampleFace {
        let face = crate::engine::mesh::procedural::procedural_face(target_vertices);
        SampleFace::assemble(SampleKind::Procedural, face.mesh, face.features, [0.0, 0.0])
    }

    /// The ICT-FaceKit neutral face with its 16 features (parsed from the
    /// compiled-in OBJ; a few milliseconds).
    ///
    /// # Errors
    /// Only if the compiled-in asset were broken (a test parses it).
    pub fn ict() -> Result<SampleFace, crate::engine::mesh::MeshError> {
        let mesh = crate::engine::mesh::obj::parse(ICT_FACE_OBJ.as_bytes(), &Default::default())?;
        mesh.validate(&Default::default())?;
        let features = ICT_FEATURES.to_vec();
        // frame the face: brows to chin, centred between the eyes and mouth
        let ys: Vec<f64> = features.iter().map(|&f| mesh.positions[f][1]).collect();
        let (lo, hi) = ys
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &y| {
                (a.min(y), b.max(y))
            });
        Ok(SampleFace::assemble(
            SampleKind::Face,
            mesh,
            features,
            [0.0, 0.5 * (lo + hi) - 1.0],
        ))
    }

    fn assemble(
        kind: SampleKind,
        mesh: Mesh,
        features: Vec<usize>,
        centre: [f64; 2],
    ) -> SampleFace {
        let camera = OrthoCamera {
            px_per_unit: PIXELS_PER_UNIT,
            centre,
            width: IMAGE_WIDTH,
            height: IMAGE_HEIGHT,
        };
        let rest: Vec<[f64; 3]> = features.iter().map(|&f| mesh.positions[f]).collect();
        let skin = Skin::from_features(&rest);
        let reference_points = rest.iter().map(|&p| camera.project(p)).collect();
        SampleFace {
            kind,
            mesh,
            features,
            reference_points,
            camera,
            skin,
        }
    }

    /// The vertices `anchors: "auto"` holds for this face's features
    /// (`weld_tolerance` as in the session options).
    pub fn auto_anchors(&self, weld_tolerance: f64) -> Vec<usize> {
        let rest: Vec<[f64; 3]> = self
            .features
            .iter()
            .map(|&f| self.mesh.positions[f])
            .collect();
        crate::engine::deform::anchors::auto_anchors(
            &self.mesh,
            &self.features,
            &rest,
            crate::engine::deform::anchors::AUTO_ANCHOR_FACTOR,
            weld_tolerance,
        )
    }

    /// Width of the mouth (distance of the mouth corners), mesh units.
    pub fn mouth_width(&self) -> f64 {
        let [a, b] = MOUTH_CORNERS.map(|k| self.mesh.positions[self.features[k]]);
        crate::engine::geom::norm(crate::engine::geom::sub(a, b))
    }

    /// The scripted clip's feature displacements at `t` seconds
    /// ([`clip_displacements`]), scaled to this face's mouth width.
    pub fn clip_displacements(&self, t: f64) -> Vec<[f64; 3]> {
        let s = self.mouth_width() / CLIP_MOUTH_WIDTH;
        clip_displacements(t)
            .into_iter()
            .map(|d| d.map(|x| x * s))
            .collect()
    }

    /// Renders the face at `positions` (upload order, mesh units) with its
    /// skin and camera.
    pub fn render(&self, positions: &[[f64; 3]]) -> image::RgbImage {
        crate::output::render::render(&self.mesh, positions, &|p| self.skin.at(p), &self.camera)
    }
}

impl SampleFace {
    /// The features' image positions (pixels, y down) at clip time `t`
    /// seconds: the reference layout moved by [`clip_displacements`] through
    /// the sample camera.
    pub fn clip_points(&self, t: f64) -> Vec<[f64; 2]> {
        self.reference_points
            .iter()
            .zip(self.clip_displacements(t))
            .map(|(r, d)| {
                [
                    r[0] + d[0] * self.camera.px_per_unit,
                    r[1] - d[1] * self.camera.px_per_unit,
                ]
            })
            .collect()
    }
}

/// Hash-based value in [0, 1) for an integer lattice point.
fn lattice(i: i64, j: i64, seed: u64) -> f64 {
    let mut h = (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (j as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
        ^ seed;
    h ^= h >> 31;
    h = h.wrapping_mul(0xBF58_476D_1CE4_E5B9);
    h ^= h >> 29;
    (h >> 11) as f64 / (1u64 << 53) as f64
}

/// Smooth value noise at `(x, y)` with lattice spacing `cell`, in [0, 1).
fn value_noise(x: f64, y: f64, cell: f64, seed: u64) -> f64 {
    let (gx, gy) = (x / cell, y / cell);
    let (i, j) = (gx.floor(), gy.floor());
    let (fx, fy) = (gx - i, gy - j);
    let s = |t: f64| t * t * (3.0 - 2.0 * t);
    let (i, j) = (i as i64, j as i64);
    let a = lattice(i, j, seed) + s(fx) * (lattice(i + 1, j, seed) - lattice(i, j, seed));
    let b =
        lattice(i, j + 1, seed) + s(fx) * (lattice(i + 1, j + 1, seed) - lattice(i, j + 1, seed));
    a + s(fy) * (b - a)
}

/// A face's skin texture (linear RGB, 0–1) as a function of the rest
/// position: a skin tone with freckle-scale texture everywhere (so every
/// feature window has structure), dark eyes and eyebrows, dark nostrils, red
/// lips with dark corners, all placed from the 16 features' rest positions
/// and sized by the mouth width.
#[derive(Debug, Clone, PartialEq)]
pub struct Skin {
    /// Length scale: mouth width ÷ 5, so the procedural face has scale 1.
    scale: f64,
    /// Eye ellipses: centre and half axes (x, y), mesh units.
    eyes: [([f64; 2], [f64; 2]); 2],
    /// Brows: inner and outer ends (x, y).
    brows: [([f64; 2], [f64; 2]); 2],
    /// Nostril centres (x, y).
    nostrils: [[f64; 2]; 2],
    /// Mouth corners (x, y).
    corners: [[f64; 2]; 2],
    /// Lip ellipse: centre and half axes.
    lips: ([f64; 2], [f64; 2]),
}

impl Skin {
    /// Places the texture from the 16 features' rest positions (mesh units,
    /// [`FEATURE_NAMES`] order).
    pub fn from_features(f: &[[f64; 3]]) -> Skin {
        let xy = |k: usize| f.get(k).map_or([0.0, 0.0], |p| [p[0], p[1]]);
        let mid = |a: [f64; 2], b: [f64; 2]| [0.5 * (a[0] + b[0]), 0.5 * (a[1] + b[1])];
        let half =
            |a: [f64; 2], b: [f64; 2]| 0.5 * ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt();
        let (mr, ml) = (xy(12), xy(13));
        let scale = (2.0 * half(mr, ml) / CLIP_MOUTH_WIDTH).max(1e-3);
        let eye = |outer: usize, inner: usize| {
            let h = half(xy(outer), xy(inner));
            (mid(xy(outer), xy(inner)), [1.08 * h, 0.375 * h])
        };
        let sub = xy(11);
        let nostril = |ala: [f64; 2]| {
            [
                0.58 * ala[0] + 0.42 * sub[0],
                0.5 * (ala[1] + sub[1]) - 0.1 * scale,
            ]
        };
        let (upper, lower) = (xy(14), xy(15));
        let lip_centre = [0.5 * (mr[0] + ml[0]), 0.5 * (upper[1] + lower[1])];
        Skin {
            scale,
            eyes: [eye(4, 5), eye(7, 6)],
            brows: [(xy(1), xy(0)), (xy(2), xy(3))],
            nostrils: [nostril(xy(9)), nostril(xy(10))],
            corners: [mr, ml],
            lips: (
                lip_centre,
                [
                    half(mr, ml) + 0.2 * scale,
                    (0.46 * (upper[1] - lower[1]).abs()).max(0.3 * scale),
                ],
            ),
        }
    }

    /// The colour at rest position `p` (mesh units).
    pub fn at(&self, p: [f64; 3]) -> [f32; 3] {
        let (x, y) = (p[0], p[1]);
        let s = self.scale;
        let fine = value_noise(x, y, 0.22 * s, 1) - 0.5;
        let mid = value_noise(x, y, 0.6 * s, 2) - 0.5;
        let mut c = [0.86, 0.66, 0.55].map(|v: f64| v * (1.0 + 0.45 * fine + 0.25 * mid));
        let mut darken = |amount: f64, tint: [f64; 3]| {
            for k in 0..3 {
                c[k] = c[k] * (1.0 - amount) + tint[k] * amount;
            }
        };
        let ellipse = |centre: [f64; 2], half: [f64; 2]| {
            ((x - centre[0]) / half[0]).powi(2) + ((y - centre[1]) / half[1]).powi(2)
        };
        for (centre, half) in self.eyes {
            let e = ellipse(centre, half);
            if e < 1.0 {
                darken(0.85 * (1.0 - e).sqrt(), [0.12, 0.09, 0.08]);
            }
        }
        for (inner, outer) in self.brows {
            // an arched band through both ends, 10 % past each
            let (dx, dy) = (outer[0] - inner[0], outer[1] - inner[1]);
            let len2 = (dx * dx + dy * dy).max(1e-12);
            let t = ((x - inner[0]) * dx + (y - inner[1]) * dy) / len2;
            if (-0.1..=1.1).contains(&t) {
                let u = 2.0 * t - 1.0;
                let line_y = inner[1] + t * dy + 0.25 * s * (1.0 - u * u);
                if (y - line_y).abs() < 0.22 * s {
                    darken(0.8, [0.2, 0.13, 0.09]);
                }
            }
        }
        for n in self.nostrils {
            if ellipse(n, [0.3 * s, 0.18 * s]) < 1.0 {
                darken(0.8, [0.15, 0.07, 0.06]);
            }
        }
        for m in self.corners {
            if ellipse(m, [0.35 * s, 0.25 * s]) < 1.0 {
                darken(0.7, [0.25, 0.08, 0.08]);
            }
        }
        if ellipse(self.lips.0, self.lips.1) < 1.0 {
            darken(0.5, [0.72, 0.25, 0.27]);
        }
        c.map(|v| v as f32)
    }
}

fn bump(t: f64, start: f64, len: f64) -> f64 {
    if t <= start || t >= start + len {
        0.0
    } else {
        0.5 - 0.5 * (2.0 * std::f64::consts::PI * (t - start) / len).cos()
    }
}

/// Length of the scripted clip, seconds.
pub const CLIP_SECONDS: f64 = 4.0;

/// Feature displacements of the scripted clip at time `t` seconds, in
/// sample mesh units (XY only): smile, open mouth, raised brows, a squint
/// (blink) and speech-like mouth movement. Scale by the ratio of mouth widths
/// to use it on another face with the same feature order.
pub fn clip_displacements(t: f64) -> Vec<[f64; 3]> {
    let smile = bump(t, 0.0, 1.2);
    let open = bump(t, 0.8, 1.0);
    let brows = bump(t, 1.6, 1.0);
    let blink = bump(t, 2.2, 0.3);
    let speech_env = bump(t, 2.6, 1.4);
    let speech = speech_env * (0.5 + 0.5 * (2.0 * std::f64::consts::PI * 4.0 * t).sin());
    let mut d = vec![[0.0f64; 3]; 16];
    for (k, s) in [(0, -1.0), (1, -1.0), (2, 1.0), (3, 1.0)] {
        d[k][1] += 0.55 * brows + if k == 1 || k == 2 { 0.1 * brows } else { 0.0 };
        d[k][0] += 0.05 * s * brows;
    }
    for (k, s) in [(4, -1.0), (7, 1.0)] {
        d[k][1] += 0.12 * blink + 0.08 * smile;
        d[k][0] += 0.05 * s * smile;
    }
    for k in [9, 10] {
        d[k][1] += 0.12 * smile;
        d[k][0] += if k == 9 { -0.1 } else { 0.1 } * smile;
    }
    d[12][0] -= 0.55 * smile - 0.2 * open - 0.15 * speech;
    d[13][0] += 0.55 * smile - 0.2 * open - 0.15 * speech;
    d[12][1] += 0.45 * smile - 0.2 * open;
    d[13][1] += 0.45 * smile - 0.2 * open;
    d[14][1] += 0.15 * smile + 0.15 * open + 0.1 * speech;
    d[15][1] -= 1.2 * open + 0.5 * speech - 0.05 * smile;
    d
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn renders_the_face_in_front_of_the_background() {
        let face = SampleFace::procedural(3000);
        let img = face.render(&face.mesh.positions);
        let centre = img.get_pixel(320, 240);
        let corner = img.get_pixel(2, 2);
        assert_ne!(centre, corner);
        assert_eq!(*corner, image::Rgb([24, 26, 30]));
        // the eyes are darker than the cheeks
        let eye = face.camera.project([-3.0, 2.5, 0.0]);
        let cheek = face.camera.project([-4.0, -1.5, 0.0]);
        let lum = |p: [f64; 2]| {
            img.get_pixel(p[0] as u32, p[1] as u32)
                .0
                .iter()
                .map(|&c| u32::from(c))
                .sum::<u32>()
        };
        assert!(lum(eye) < lum(cheek));
    }

    #[test]
    fn height_field_has_no_folded_triangle_at_any_resolution() {
        for n in [600, 5000, 40_000] {
            let f = SampleFace::procedural(n);
            for t in &f.mesh.triangles {
                let v = t.map(|i| f.mesh.positions[i as usize]);
                let nz = (v[1][0] - v[0][0]) * (v[2][1] - v[0][1])
                    - (v[1][1] - v[0][1]) * (v[2][0] - v[0][0]);
                assert!(
                    nz > 0.0,
                    "{n} vertices: triangle {t:?} is folded or flat in XY"
                );
            }
        }
    }

    #[test]
    fn the_ict_face_loads_framed_with_dark_eyes_and_lips() {
        let f = SampleFace::ict().unwrap();
        assert_eq!(f.mesh.positions.len(), 11_248);
        assert_eq!(f.kind, SampleKind::Face);
        for p in &f.reference_points {
            assert!(
                p[0] > 40.0 && p[0] < 600.0 && p[1] > 40.0 && p[1] < 440.0,
                "{p:?}"
            );
        }
        assert!((f.mouth_width() - 5.07).abs() < 0.01, "{}", f.mouth_width());
        let rest = |k: usize| f.mesh.positions[f.features[k]];
        let lum = |c: [f32; 3]| c.iter().sum::<f32>();
        let eye = crate::engine::geom::scale(crate::engine::geom::add(rest(4), rest(5)), 0.5);
        let cheek = [rest(4)[0], rest(9)[1], 0.0];
        assert!(lum(f.skin.at(eye)) < 0.5 * lum(f.skin.at(cheek)));
        let lip = [0.0, 0.5 * (rest(14)[1] + rest(15)[1]), 0.0];
        let c = f.skin.at(lip);
        assert!(c[0] > 1.5 * c[2], "lips are red: {c:?}");
    }

    #[test]
    fn face_is_valid_irregular_and_has_distinct_features() {
        let f = SampleFace::procedural(3000);
        f.mesh.validate(&Default::default()).unwrap();
        let n = f.mesh.positions.len();
        assert!((2000..4500).contains(&n), "{n} vertices");
        let mut s = f.features.clone();
        s.sort_unstable();
        s.dedup();
        assert_eq!(s.len(), 16);
        let adj = crate::engine::laplacian::topology::FaceAdjacency::new(&f.mesh.triangles);
        assert!(!crate::engine::laplacian::dual::three_colourable(
            n,
            &f.mesh.triangles,
            &adj
        ));
        assert_eq!(adj.nonmanifold_edges, 0);
        // the mouth slit is a hole: corners are distinct from lip centres
        let w = (f.mesh.positions[f.features[13]][0] - f.mesh.positions[f.features[12]][0]).abs();
        assert!((4.5..5.5).contains(&w), "mouth width {w}");
        assert!(f.mesh.positions[f.features[14]][1] > f.mesh.positions[f.features[15]][1]);
    }
}

/// Frames in the scripted sample clip (at 25 fps).
pub const CLIP_FRAMES: usize = 100;

/// Whether the head moves in the sample clip.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ClipMotion {
    /// The head stays still (the paper's setting).
    #[default]
    None,
    /// The head turns (yaw ±20°, pitch ±8°, roll ±5°) and shifts while the
    /// face performs the same expressions.
    Head,
}

/// The rigid head motion of [`ClipMotion::Head`] at `t` seconds: rotation
/// (row-major 3×3) about `pivot`, then a translation, mesh units. Identity
/// at `t = 0`, so the reference frame is the neutral, frontal face.
pub fn head_motion(t: f64, pivot: [f64; 3], scale: f64) -> impl Fn([f64; 3]) -> [f64; 3] {
    use std::f64::consts::PI;
    let yaw = 20f64.to_radians() * (2.0 * PI * t / CLIP_SECONDS).sin();
    let pitch = 8f64.to_radians() * (2.0 * PI * t / 2.5).sin();
    let roll = 5f64.to_radians() * (2.0 * PI * t / 3.2).sin();
    let shift = [
        1.2 * scale * (2.0 * PI * t / 3.0).sin(),
        0.5 * scale * (2.0 * PI * t / 2.0).sin(),
        0.0,
    ];
    let r = nalgebra::Rotation3::from_euler_angles(pitch, yaw, roll);
    move |p: [f64; 3]| {
        let q = r * nalgebra::Vector3::from(crate::engine::geom::sub(p, pivot));
        [
            q.x + pivot[0] + shift[0],
            q.y + pivot[1] + shift[1],
            q.z + pivot[2] + shift[2],
        ]
    }
}

/// The scripted clip solved on a sample face: per-frame vertex positions
/// (with the head motion applied, if any) and the ground-truth image
/// positions of the 16 features.
#[derive(Debug, Clone)]
pub struct SampleClip {
    /// The face (rest mesh, features, reference layout).
    pub face: std::sync::Arc<SampleFace>,
    /// Whether the head moves.
    pub motion: ClipMotion,
    frames: Vec<Vec<[f32; 3]>>,
    /// Per frame, the features projected by the sample camera, pixels.
    pub points: Vec<Vec<[f64; 2]>>,
}

impl SampleClip {
    /// Solves the [`CLIP_FRAMES`] frames of the face's scripted
    /// displacements (warm-chained, default options, automatic anchors),
    /// then applies the head motion.
    ///
    /// # Errors
    /// A deformation error (not expected for the built-in faces).
    pub fn new(
        face: std::sync::Arc<SampleFace>,
        motion: ClipMotion,
    ) -> Result<SampleClip, crate::engine::deform::DeformError> {
        let options = crate::engine::deform::DeformOptions::default();
        let rest: Vec<[f64; 3]> = face
            .features
            .iter()
            .map(|&f| face.mesh.positions[f])
            .collect();
        let anchors = face.auto_anchors(options.weld_tolerance);
        let session = crate::engine::deform::DeformationSession::new(
            &face.mesh,
            &face.features,
            &anchors,
            options,
        )?;
        let disps: Vec<Vec<[f64; 3]>> = (0..CLIP_FRAMES)
            .map(|k| face.clip_displacements(k as f64 / 25.0))
            .collect();
        let threads = std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1);
        let solved = crate::engine::deform::solve_sequence(&session, &disps, threads)?;
        // the head turns about a point behind the nose, at the neck's depth
        let n = rest.len().max(1) as f64;
        let c = rest.iter().fold([0.0; 3], |a, p| {
            crate::engine::geom::add(a, crate::engine::geom::scale(*p, 1.0 / n))
        });
        let s = face.mouth_width() / CLIP_MOUTH_WIDTH;
        let pivot = [c[0], c[1] - 2.0 * s, c[2] - 8.0 * s];
        let mut points = Vec::with_capacity(CLIP_FRAMES);
        let mut frames = Vec::with_capacity(CLIP_FRAMES);
        for (k, f) in solved.into_iter().enumerate() {
            let posed: Vec<[f64; 3]> = match motion {
                ClipMotion::None => f.positions,
                ClipMotion::Head => {
                    let m = head_motion(k as f64 / 25.0, pivot, s);
                    f.positions.into_iter().map(m).collect()
                }
            };
            points.push(
                face.features
                    .iter()
                    .map(|&i| face.camera.project(posed[i]))
                    .collect(),
            );
            frames.push(posed.iter().map(|p| p.map(|x| x as f32)).collect());
        }
        Ok(SampleClip {
            face,
            motion,
            frames,
            points,
        })
    }

    /// Renders frame `n` (`None` past the end).
    pub fn frame_image(&self, n: usize) -> Option<image::RgbImage> {
        let f = self.frames.get(n)?;
        let pos: Vec<[f64; 3]> = f.iter().map(|p| p.map(f64::from)).collect();
        Some(self.face.render(&pos))
    }

    /// Renders the neutral face (the reference frame).
    pub fn reference_image(&self) -> image::RgbImage {
        self.face.render(&self.face.mesh.positions)
    }
}

/// Encodes an RGB image as JPEG at quality 90 (a camera's or ffmpeg's
/// frames; an in-memory write cannot fail).
pub fn jpeg(img: &image::RgbImage) -> Vec<u8> {
    let mut out = Vec::new();
    let encoder = image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 90);
    let _ = img.write_with_encoder(encoder);
    out
}

/// Encodes an RGB image as PNG (an in-memory write cannot fail).
pub fn png(img: &image::RgbImage) -> Vec<u8> {
    let mut out = Vec::new();
    let _ = img.write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png);
    out
}
