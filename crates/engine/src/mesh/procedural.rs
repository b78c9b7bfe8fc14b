//! The procedural face: a height field over an ellipse (mesh units ≈ cm,
//! y up, looking down +Z) with a dome, eye sockets, a brow ridge, a nose
//! with alae, lips and a mouth slit, at any resolution. The built-in
//! `procedural` sample and the engine's own tests use it.
//!
//! The lower lip's vertices are copies of the upper lip's, slightly below,
//! so the slit opens. The triangulation is a jittered grid with random
//! diagonals: irregular, so the dual operator is not 3-colourable (spec
//! §2.1). Everything is deterministic (fixed seeds).

use super::Mesh;

/// Half width of the face ellipse, mesh units.
const HALF_W: f64 = 7.5;
/// Half height of the face ellipse, mesh units.
const HALF_H: f64 = 10.0;
/// Height of the mouth line, mesh units.
const MOUTH_Y: f64 = -4.6;
/// Half width of the mouth slit, mesh units.
pub const MOUTH_HALF_WIDTH: f64 = 2.5;

/// A procedural face mesh and its 16 features (vertex ids, in the samples'
/// feature order: brows, eye corners, nose, mouth corners, lip centres).
#[derive(Debug, Clone)]
pub struct ProceduralFace {
    /// The mesh, with UVs from the orthographic front projection.
    pub mesh: Mesh,
    /// The 16 feature vertex ids.
    pub features: Vec<usize>,
}

fn gauss(x: f64, y: f64, cx: f64, cy: f64, sx: f64, sy: f64) -> f64 {
    (-((x - cx).powi(2) / (2.0 * sx * sx) + (y - cy).powi(2) / (2.0 * sy * sy))).exp()
}

/// Height of the face surface at `(x, y)`, mesh units.
fn height(x: f64, y: f64) -> f64 {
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

/// A xorshift generator: the jitter and the diagonals, reproducibly.
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// The jittered grid: its spacing, size, and which row is the mouth line.
struct Grid {
    h: f64,
    nx: i64,
    ny: i64,
    y_origin: f64,
    mouth_row: i64,
}

impl Grid {
    fn new(target_vertices: usize) -> Grid {
        let target = target_vertices.max(500) as f64;
        let h = (std::f64::consts::PI * HALF_W * HALF_H / target).sqrt();
        let nx = (2.0 * HALF_W / h).ceil() as i64 + 1;
        let ny = (2.0 * HALF_H / h).ceil() as i64 + 1;
        // Snap the grid so one row sits exactly on the mouth line.
        let y_origin = MOUTH_Y - ((MOUTH_Y + HALF_H) / h).round() * h;
        let mouth_row = ((MOUTH_Y - y_origin) / h).round() as i64;
        Grid {
            h,
            nx,
            ny,
            y_origin,
            mouth_row,
        }
    }
    fn x(&self, i: i64) -> f64 {
        -HALF_W + i as f64 * (2.0 * HALF_W) / (self.nx - 1) as f64
    }
    fn y(&self, j: i64) -> f64 {
        self.y_origin + j as f64 * self.h
    }
    fn inside(&self, i: i64, j: i64) -> bool {
        (self.x(i) / HALF_W).powi(2) + (self.y(j) / HALF_H).powi(2) <= 1.0
    }
    /// Whether column `i` lies on the open part of the mouth slit.
    fn is_slit(&self, i: i64) -> bool {
        self.x(i).abs() < MOUTH_HALF_WIDTH - 1e-9
    }
    /// The grid cells whose four corners are inside the ellipse.
    fn quads(&self) -> Vec<(i64, i64)> {
        let mut quads = Vec::new();
        for j in 0..self.ny - 1 {
            for i in 0..self.nx - 1 {
                let corners = [(i, j), (i + 1, j), (i + 1, j + 1), (i, j + 1)];
                if corners.iter().all(|&(a, b)| self.inside(a, b)) {
                    quads.push((i, j));
                }
            }
        }
        quads
    }
}

/// The vertices made so far, one per grid node, plus the lower-lip copies
/// of the mouth row.
struct Vertices<'a> {
    grid: &'a Grid,
    id: Vec<Option<u32>>,
    lower: Vec<Option<u32>>,
    positions: Vec<[f64; 3]>,
    rng: Rng,
}

impl Vertices<'_> {
    /// The vertex at node `(i, j)` (its lower-lip copy when `below`),
    /// made on first use.
    fn at(&mut self, i: i64, j: i64, below: bool) -> u32 {
        let g = self.grid;
        let slot = if below {
            self.lower[i as usize]
        } else {
            self.id[(j * g.nx + i) as usize]
        };
        if let Some(v) = slot {
            return v;
        }
        let (mut x, mut y) = (g.x(i), g.y(j));
        let border = [(i - 1, j), (i + 1, j), (i, j - 1), (i, j + 1)]
            .iter()
            .any(|&(a, b)| !g.inside(a, b));
        if j == g.mouth_row && g.x(i).abs() < MOUTH_HALF_WIDTH + g.h {
            // lips: x jitter only; the lower lip sits slightly below
            if !border {
                x += (self.rng.next() - 0.5) * 0.3 * g.h * f64::from(u8::from(g.is_slit(i)));
            }
            if below {
                let t = 1.0 - (x / MOUTH_HALF_WIDTH).powi(2);
                y -= g.h * (0.12 + 0.25 * t.max(0.0));
            }
        } else if !border {
            x += (self.rng.next() - 0.5) * 0.5 * g.h;
            y += (self.rng.next() - 0.5) * 0.5 * g.h;
        }
        let v = self.positions.len() as u32;
        self.positions.push([x, y, height(x, y)]);
        if below {
            self.lower[i as usize] = Some(v);
        } else {
            self.id[(j * g.nx + i) as usize] = Some(v);
        }
        v
    }
}

/// The nearest vertex to `(lx, ly)` in the xy plane.
fn nearest(positions: &[[f64; 3]], lx: f64, ly: f64) -> usize {
    let d = |p: &[f64; 3]| (p[0] - lx).powi(2) + (p[1] - ly).powi(2);
    positions
        .iter()
        .enumerate()
        .min_by(|a, b| d(a.1).total_cmp(&d(b.1)))
        .map_or(0, |(k, _)| k)
}

/// The 16 features: the nearest vertex to each landmark; the mouth corners
/// exactly at the slit's ends.
fn features(grid: &Grid, verts: &Vertices<'_>) -> Vec<usize> {
    const LANDMARKS: [(f64, f64); 12] = [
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
    let positions = &verts.positions;
    let corner = |sign: f64| -> usize {
        let i = (0..grid.nx)
            .filter(|&i| !grid.is_slit(i) && grid.x(i) * sign > 0.0)
            .min_by(|&a, &b| grid.x(a).abs().total_cmp(&grid.x(b).abs()))
            .unwrap_or(0);
        verts.id[(grid.mouth_row * grid.nx + i) as usize].map_or(0, |v| v as usize)
    };
    let mut features: Vec<usize> = LANDMARKS
        .iter()
        .map(|&(lx, ly)| nearest(positions, lx, ly))
        .collect();
    features.push(corner(-1.0));
    features.push(corner(1.0));
    // lip centres on the outer lip contour (iBUG 51 and 57), clear of the slit
    features.push(nearest(positions, 0.0, MOUTH_Y + 0.65));
    features.push(nearest(positions, 0.0, MOUTH_Y - 0.65));
    features
}

/// Builds the procedural face with about `target_vertices` vertices (at
/// least ~500).
pub fn procedural_face(target_vertices: usize) -> ProceduralFace {
    let grid = Grid::new(target_vertices);
    let mut verts = Vertices {
        grid: &grid,
        id: vec![None; (grid.nx * grid.ny) as usize],
        lower: vec![None; grid.nx as usize],
        positions: Vec::new(),
        rng: Rng(0x9E37_79B9_7F4A_7C15),
    };
    let quads = grid.quads();
    let mut triangles = Vec::with_capacity(quads.len() * 2);
    let mut diag_rng = Rng(0xD1B5_4A32_D192_ED03);
    for &(i, j) in &quads {
        // quads just below the mouth row take the lower-lip copies
        let below =
            |ii: i64, jj: i64| jj == grid.mouth_row && j == grid.mouth_row - 1 && grid.is_slit(ii);
        let mut v = |ii: i64, jj: i64| verts.at(ii, jj, below(ii, jj));
        let (a, b, c, d) = (v(i, j), v(i + 1, j), v(i + 1, j + 1), v(i, j + 1));
        if diag_rng.next() < 0.5 {
            triangles.push([a, b, c]);
            triangles.push([a, c, d]);
        } else {
            triangles.push([a, b, d]);
            triangles.push([b, c, d]);
        }
    }
    let features = features(&grid, &verts);
    let positions = verts.positions;
    let uvs = positions
        .iter()
        .map(|p| {
            [
                ((p[0] + HALF_W) / (2.0 * HALF_W)) as f32,
                ((HALF_H - p[1]) / (2.0 * HALF_H)) as f32,
            ]
        })
        .collect();
    ProceduralFace {
        mesh: Mesh {
            positions,
            triangles,
            uvs: Some(uvs),
            morph_targets: Vec::new(),
        },
        features,
    }
}
