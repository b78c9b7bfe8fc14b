//! The built-in sample: a procedural face with 16 features, its neutral 2D
//! layout and a scripted expression clip.
//!
//! The face is a height field over an ellipse (mesh units ≈ cm, y up, looking
//! down +Z): a dome with eye sockets, a brow ridge, a nose with alae, lips
//! and a mouth slit (the lower lip's vertices are copies of the upper lip's,
//! slightly below, so the slit opens). The triangulation is a jittered grid
//! with random diagonals: irregular, so the dual operator is not
//! 3-colourable (spec §2.1). Resolution is configurable for benchmarks.
//!
//! Feature order (R = the subject's right = mesh −X): brow R outer, brow R
//! inner, brow L inner, brow L outer, eye R outer, eye R inner, eye L inner,
//! eye L outer, nose tip, nose R ala, nose L ala, subnasale, mouth R corner,
//! mouth L corner, upper lip centre, lower lip centre (on the outer lip
//! contour, iBUG points 51 and 57). Mouth corners are
//! features 12 and 13.

use crate::mesh::Mesh;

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

const HALF_W: f64 = 7.5;
const HALF_H: f64 = 10.0;
const MOUTH_Y: f64 = -4.6;
const MOUTH_HALF: f64 = 2.5;

/// A generated face.
#[derive(Debug, Clone)]
pub struct SampleFace {
    /// The mesh (with UVs from the orthographic front projection).
    pub mesh: Mesh,
    /// The 16 feature vertex indices.
    pub features: Vec<usize>,
    /// The features on the neutral sample image, pixels (y down).
    pub reference_points: Vec<[f64; 2]>,
}

fn gauss(x: f64, y: f64, cx: f64, cy: f64, sx: f64, sy: f64) -> f64 {
    (-((x - cx).powi(2) / (2.0 * sx * sx) + (y - cy).powi(2) / (2.0 * sy * sy))).exp()
}

/// Height of the face surface at `(x, y)`, mesh units.
pub fn height(x: f64, y: f64) -> f64 {
    let r = 1.0 - (x / 8.6).powi(2) - (y / 11.5).powi(2);
    let dome = 6.0 * r.max(0.0).sqrt();
    let nose_ridge = 2.0 * gauss(x, y, 0.0, 0.6, 0.75, 1.9);
    let nose_tip = 0.9 * gauss(x, y, 0.0, -1.0, 0.8, 0.7);
    let alae = 0.6 * (gauss(x, y, -1.3, -1.6, 0.45, 0.4) + gauss(x, y, 1.3, -1.6, 0.45, 0.4));
    let sockets = -0.9 * (gauss(x, y, -3.0, 2.5, 1.3, 0.9) + gauss(x, y, 3.0, 2.5, 1.3, 0.9));
    let brow = 0.45 * gauss(x, y, -3.0, 4.2, 1.8, 0.5) + 0.45 * gauss(x, y, 3.0, 4.2, 1.8, 0.5);
    let lips = 0.6 * gauss(x, y, 0.0, MOUTH_Y, 2.2, 0.7);
    let chin = 0.4 * gauss(x, y, 0.0, -7.6, 1.8, 1.0);
    dome + nose_ridge + nose_tip + alae + sockets + brow + lips + chin
}

struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// Orthographic sample camera: mesh `(x, y)` to image pixels (y down).
pub fn project(p: [f64; 3]) -> [f64; 2] {
    [
        IMAGE_WIDTH as f64 / 2.0 + p[0] * PIXELS_PER_UNIT,
        IMAGE_HEIGHT as f64 / 2.0 - p[1] * PIXELS_PER_UNIT,
    ]
}

impl SampleFace {
    /// Builds a face with about `target_vertices` vertices (at least ~500).
    pub fn new(target_vertices: usize) -> SampleFace {
        let target = target_vertices.max(500) as f64;
        let h = (std::f64::consts::PI * HALF_W * HALF_H / target).sqrt();
        let nx = (2.0 * HALF_W / h).ceil() as i64 + 1;
        let ny = (2.0 * HALF_H / h).ceil() as i64 + 1;
        // Snap the grid so one row sits exactly on the mouth line.
        let y_origin = MOUTH_Y - ((MOUTH_Y + HALF_H) / h).round() * h;
        let mouth_row = ((MOUTH_Y - y_origin) / h).round() as i64;
        let mut rng = Rng(0x9E37_79B9_7F4A_7C15);
        let inside = |x: f64, y: f64| (x / HALF_W).powi(2) + (y / HALF_H).powi(2) <= 1.0;
        let gx = |i: i64| -HALF_W + i as f64 * (2.0 * HALF_W) / (nx - 1) as f64;
        let gy = |j: i64| y_origin + j as f64 * h;
        let mut id = vec![u32::MAX; (nx * ny) as usize];
        let mut lower = vec![u32::MAX; nx as usize];
        let mut positions: Vec<[f64; 3]> = Vec::new();
        let mut quads = Vec::new();
        for j in 0..ny - 1 {
            for i in 0..nx - 1 {
                let corners = [(i, j), (i + 1, j), (i + 1, j + 1), (i, j + 1)];
                if corners.iter().all(|&(a, b)| inside(gx(a), gy(b))) {
                    quads.push((i, j));
                }
            }
        }
        let is_slit = |i: i64| gx(i).abs() < MOUTH_HALF - 1e-9;
        let mut vertex =
            |i: i64, j: i64, below: bool, positions: &mut Vec<[f64; 3]>, rng: &mut Rng| -> u32 {
                let slot = if below {
                    &mut lower[i as usize]
                } else {
                    &mut id[(j * nx + i) as usize]
                };
                if *slot == u32::MAX {
                    let mut x = gx(i);
                    let mut y = gy(j);
                    let border = [(i - 1, j), (i + 1, j), (i, j - 1), (i, j + 1)]
                        .iter()
                        .any(|&(a, b)| !inside(gx(a), gy(b)));
                    if j == mouth_row && gx(i).abs() < MOUTH_HALF + h {
                        // lips: x jitter only; the lower lip sits slightly below
                        if !border {
                            x += (rng.next() - 0.5) * 0.3 * h * f64::from(u8::from(is_slit(i)));
                        }
                        if below {
                            let t = 1.0 - (x / MOUTH_HALF).powi(2);
                            y -= h * (0.12 + 0.25 * t.max(0.0));
                        }
                    } else if !border {
                        x += (rng.next() - 0.5) * 0.5 * h;
                        y += (rng.next() - 0.5) * 0.5 * h;
                    }
                    *slot = positions.len() as u32;
                    positions.push([x, y, height(x, y)]);
                }
                *slot
            };
        let mut triangles = Vec::with_capacity(quads.len() * 2);
        let mut diag_rng = Rng(0xD1B5_4A32_D192_ED03);
        for &(i, j) in &quads {
            // quads just below the mouth row take the lower-lip copies
            let use_lower = |ii: i64, jj: i64| jj == mouth_row && j == mouth_row - 1 && is_slit(ii);
            let mut v = |ii: i64, jj: i64, positions: &mut Vec<[f64; 3]>, rng: &mut Rng| {
                vertex(ii, jj, use_lower(ii, jj), positions, rng)
            };
            let a = v(i, j, &mut positions, &mut rng);
            let b = v(i + 1, j, &mut positions, &mut rng);
            let c = v(i + 1, j + 1, &mut positions, &mut rng);
            let d = v(i, j + 1, &mut positions, &mut rng);
            if diag_rng.next() < 0.5 {
                triangles.push([a, b, c]);
                triangles.push([a, c, d]);
            } else {
                triangles.push([a, b, d]);
                triangles.push([b, c, d]);
            }
        }
        // Features: nearest vertex to each landmark; lips and corners exact.
        let corner_i = |sign: f64| -> i64 {
            (0..nx)
                .filter(|&i| !is_slit(i) && gx(i) * sign > 0.0)
                .min_by(|&a, &b| gx(a).abs().total_cmp(&gx(b).abs()))
                .unwrap_or(0)
        };
        let landmarks: [(f64, f64); 12] = [
            (-4.5, 4.3),
            (-1.3, 4.0),
            (1.3, 4.0),
            (4.5, 4.3),
            (-4.2, 2.5),
            (-1.8, 2.5),
            (1.8, 2.5),
            (4.2, 2.5),
            (0.0, -1.0),
            (-1.3, -1.6),
            (1.3, -1.6),
            (0.0, -2.3),
        ];
        let nearest = |lx: f64, ly: f64| -> usize {
            positions
                .iter()
                .enumerate()
                .min_by(|a, b| {
                    ((a.1[0] - lx).powi(2) + (a.1[1] - ly).powi(2))
                        .total_cmp(&((b.1[0] - lx).powi(2) + (b.1[1] - ly).powi(2)))
                })
                .map(|(k, _)| k)
                .unwrap_or(0)
        };
        let mut features: Vec<usize> = landmarks.iter().map(|&(lx, ly)| nearest(lx, ly)).collect();
        features.push(id[(mouth_row * nx + corner_i(-1.0)) as usize] as usize);
        features.push(id[(mouth_row * nx + corner_i(1.0)) as usize] as usize);
        // lip centres on the outer lip contour (iBUG 51 and 57), clear of the slit
        features.push(nearest(0.0, MOUTH_Y + 0.65));
        features.push(nearest(0.0, MOUTH_Y - 0.65));
        let uvs = positions
            .iter()
            .map(|p| {
                [
                    ((p[0] + HALF_W) / (2.0 * HALF_W)) as f32,
                    ((HALF_H - p[1]) / (2.0 * HALF_H)) as f32,
                ]
            })
            .collect();
        let reference_points = features.iter().map(|&f| project(positions[f])).collect();
        SampleFace {
            mesh: Mesh {
                positions,
                triangles,
                uvs: Some(uvs),
            },
            features,
            reference_points,
        }
    }
}

impl SampleFace {
    /// The features' image positions (pixels, y down) at clip time `t`
    /// seconds: the reference layout moved by [`clip_displacements`] through
    /// the sample camera.
    pub fn clip_points(&self, t: f64) -> Vec<[f64; 2]> {
        self.reference_points
            .iter()
            .zip(clip_displacements(t))
            .map(|(r, d)| [r[0] + d[0] * PIXELS_PER_UNIT, r[1] - d[1] * PIXELS_PER_UNIT])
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

/// The sample face's skin (linear RGB, 0–1) at a rest position: a skin tone
/// with freckle-scale texture everywhere (so every feature window has
/// structure), dark eyes and eyebrows, dark nostrils, red lips with dark
/// corners.
pub fn skin(p: [f64; 3]) -> [f32; 3] {
    let (x, y) = (p[0], p[1]);
    let fine = value_noise(x, y, 0.22, 1) - 0.5;
    let mid = value_noise(x, y, 0.6, 2) - 0.5;
    let mut c = [0.86, 0.66, 0.55].map(|v: f64| v * (1.0 + 0.45 * fine + 0.25 * mid));
    let mut darken = |amount: f64, tint: [f64; 3]| {
        for k in 0..3 {
            c[k] = c[k] * (1.0 - amount) + tint[k] * amount;
        }
    };
    for sx in [-1.0, 1.0] {
        let eye = ((x - 3.0 * sx) / 1.3).powi(2) + ((y - 2.5) / 0.45).powi(2);
        if eye < 1.0 {
            darken(0.85 * (1.0 - eye).sqrt(), [0.12, 0.09, 0.08]);
        }
        let brow = ((x - 3.0 * sx) / 1.8).powi(2)
            + ((y - 4.25 + 0.08 * (x - 3.0 * sx).powi(2)) / 0.22).powi(2);
        if brow < 1.0 {
            darken(0.8, [0.2, 0.13, 0.09]);
        }
        let nostril = ((x - 0.75 * sx) / 0.3).powi(2) + ((y + 1.85) / 0.18).powi(2);
        if nostril < 1.0 {
            darken(0.8, [0.15, 0.07, 0.06]);
        }
        let corner = ((x - MOUTH_HALF * sx) / 0.35).powi(2) + ((y - MOUTH_Y) / 0.25).powi(2);
        if corner < 1.0 {
            darken(0.7, [0.25, 0.08, 0.08]);
        }
    }
    let lips = (x / (MOUTH_HALF + 0.2)).powi(2) + ((y - MOUTH_Y) / 0.6).powi(2);
    if lips < 1.0 {
        darken(0.5, [0.72, 0.25, 0.27]);
    }
    c.map(|v| v as f32)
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
    fn height_field_has_no_folded_triangle_at_any_resolution() {
        for n in [600, 5000, 40_000] {
            let f = SampleFace::new(n);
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
    fn face_is_valid_irregular_and_has_distinct_features() {
        let f = SampleFace::new(3000);
        f.mesh.validate(&Default::default()).unwrap();
        let n = f.mesh.positions.len();
        assert!((2000..4500).contains(&n), "{n} vertices");
        let mut s = f.features.clone();
        s.sort_unstable();
        s.dedup();
        assert_eq!(s.len(), 16);
        let adj = crate::laplacian::topology::FaceAdjacency::new(&f.mesh.triangles);
        assert!(!crate::laplacian::dual::three_colourable(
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

/// The scripted clip solved on the sample face: per-frame vertex positions
/// and the ground-truth image positions of the 16 features.
#[derive(Debug, Clone)]
pub struct SampleClip {
    /// The face (rest mesh, features, reference layout).
    pub face: std::sync::Arc<SampleFace>,
    frames: Vec<Vec<[f32; 3]>>,
    /// Per frame, the features projected by the sample camera, pixels.
    pub points: Vec<Vec<[f64; 2]>>,
}

impl SampleClip {
    /// Solves the [`CLIP_FRAMES`] frames of [`clip_displacements`] on `face`
    /// (warm-chained, default options).
    ///
    /// # Errors
    /// A deformation error (not expected for the generated face).
    pub fn new(face: std::sync::Arc<SampleFace>) -> Result<SampleClip, crate::deform::DeformError> {
        let session = crate::deform::DeformationSession::new(
            &face.mesh,
            &face.features,
            &[],
            Default::default(),
        )?;
        let disps: Vec<Vec<[f64; 3]>> = (0..CLIP_FRAMES)
            .map(|k| clip_displacements(k as f64 / 25.0))
            .collect();
        let threads = std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1);
        let solved = crate::animation::solve_clip(&session, &disps, threads)?;
        let points = solved
            .iter()
            .map(|f| {
                face.features
                    .iter()
                    .map(|&i| project(f.positions[i]))
                    .collect()
            })
            .collect();
        let frames = solved
            .into_iter()
            .map(|f| f.positions.iter().map(|p| p.map(|x| x as f32)).collect())
            .collect();
        Ok(SampleClip {
            face,
            frames,
            points,
        })
    }

    /// Renders frame `n` (`None` past the end).
    pub fn frame_image(&self, n: usize) -> Option<image::RgbImage> {
        let f = self.frames.get(n)?;
        let pos: Vec<[f64; 3]> = f.iter().map(|p| p.map(f64::from)).collect();
        Some(crate::render::render(
            &self.face.mesh,
            &pos,
            &skin,
            IMAGE_WIDTH,
            IMAGE_HEIGHT,
        ))
    }

    /// Renders the neutral face (the reference frame).
    pub fn reference_image(&self) -> image::RgbImage {
        crate::render::render(
            &self.face.mesh,
            &self.face.mesh.positions,
            &skin,
            IMAGE_WIDTH,
            IMAGE_HEIGHT,
        )
    }
}

/// Encodes an RGB image as PNG.
pub fn png(img: &image::RgbImage) -> Vec<u8> {
    let mut out = Vec::new();
    let _ = img.write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png);
    out
}
