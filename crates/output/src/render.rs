//! A small software renderer: z-buffered, Lambert-shaded triangles with a
//! surface texture, to an RGB image.
//!
//! Used for the built-in sample video: the texture is a function of the
//! *rest* position of each surface point (interpolated barycentrically), so
//! it moves with the skin when the mesh deforms and a tracker can follow it.
//! Projection is a sample camera ([`OrthoCamera`]): orthographic,
//! looking down −Z from +Z, image y down.

use image::RgbImage;
use visage_engine::mesh::Mesh;

/// An orthographic camera (the sample video's): orthographic, looking down −Z from +Z, image y down.
/// Mesh point `centre` (x, y) lands on the image centre.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OrthoCamera {
    /// Pixels per mesh unit.
    pub px_per_unit: f64,
    /// Mesh (x, y) at the image centre, mesh units.
    pub centre: [f64; 2],
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
}

impl OrthoCamera {
    /// Mesh point (mesh units, y up) to image pixels (y down).
    pub fn project(&self, p: [f64; 3]) -> [f64; 2] {
        [
            f64::from(self.width) / 2.0 + (p[0] - self.centre[0]) * self.px_per_unit,
            f64::from(self.height) / 2.0 - (p[1] - self.centre[1]) * self.px_per_unit,
        ]
    }
}

/// Surface colour (linear 0–1 RGB) at a rest position.
pub type Texture<'a> = &'a (dyn Fn([f64; 3]) -> [f32; 3] + Sync);

/// Renders `mesh` at `positions` (upload order, mesh units) into a
/// image through `camera` (its size is the image's).
pub fn render(
    mesh: &Mesh,
    positions: &[[f64; 3]],
    texture: Texture<'_>,
    camera: &OrthoCamera,
) -> RgbImage {
    let (w, h) = (camera.width as usize, camera.height as usize);
    let mut depth = vec![f64::NEG_INFINITY; w * h];
    let mut img = RgbImage::from_pixel(camera.width, camera.height, image::Rgb([24, 26, 30]));
    let normals = mesh.vertex_normals(positions);
    let light = visage_engine::geom::normalize_or([-0.35, 0.45, 1.0], [0.0, 0.0, 1.0]);
    let proj: Vec<[f64; 2]> = positions.iter().map(|p| camera.project(*p)).collect();
    for t in &mesh.triangles {
        let [a, b, c] = t.map(|i| i as usize);
        let (pa, pb, pc) = (proj[a], proj[b], proj[c]);
        let area = (pb[0] - pa[0]) * (pc[1] - pa[1]) - (pb[1] - pa[1]) * (pc[0] - pa[0]);
        if area.abs() < 1e-12 {
            continue;
        }
        let xmin = pa[0].min(pb[0]).min(pc[0]).floor().max(0.0) as usize;
        let xmax = (pa[0].max(pb[0]).max(pc[0]).ceil() as isize).min(w as isize - 1);
        let ymin = pa[1].min(pb[1]).min(pc[1]).floor().max(0.0) as usize;
        let ymax = (pa[1].max(pb[1]).max(pc[1]).ceil() as isize).min(h as isize - 1);
        if xmax < 0 || ymax < 0 {
            continue;
        }
        for y in ymin..=ymax as usize {
            for x in xmin..=xmax as usize {
                let (px, py) = (x as f64, y as f64);
                let w0 = ((pb[0] - px) * (pc[1] - py) - (pb[1] - py) * (pc[0] - px)) / area;
                let w1 = ((pc[0] - px) * (pa[1] - py) - (pc[1] - py) * (pa[0] - px)) / area;
                let w2 = 1.0 - w0 - w1;
                if w0 < -1e-9 || w1 < -1e-9 || w2 < -1e-9 {
                    continue;
                }
                let z = w0 * positions[a][2] + w1 * positions[b][2] + w2 * positions[c][2];
                let k = y * w + x;
                if z <= depth[k] {
                    continue;
                }
                depth[k] = z;
                let rest = [0, 1, 2].map(|i| {
                    w0 * mesh.positions[a][i]
                        + w1 * mesh.positions[b][i]
                        + w2 * mesh.positions[c][i]
                });
                let n = [0, 1, 2].map(|i| {
                    w0 * f64::from(normals[a][i])
                        + w1 * f64::from(normals[b][i])
                        + w2 * f64::from(normals[c][i])
                });
                let lambert = visage_engine::geom::dot(
                    visage_engine::geom::normalize_or(n, [0.0, 0.0, 1.0]),
                    light,
                )
                .max(0.0) as f32;
                let shade = 0.35 + 0.65 * lambert;
                let col = texture(rest);
                img.put_pixel(
                    x as u32,
                    y as u32,
                    image::Rgb(col.map(|c| (255.0 * (c * shade).clamp(0.0, 1.0)).round() as u8)),
                );
            }
        }
    }
    img
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_lit_triangle_covers_its_projection_and_nothing_else() {
        let mesh = Mesh {
            positions: vec![[-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [0.0, 1.0, 0.0]],
            triangles: vec![[0, 1, 2]],
            ..Default::default()
        };
        let camera = OrthoCamera {
            px_per_unit: 10.0,
            centre: [0.0, 0.0],
            width: 40,
            height: 40,
        };
        let white = |_: [f64; 3]| [1.0f32, 1.0, 1.0];
        let img = render(&mesh, &mesh.positions, &white, &camera);
        // the centroid lands at (20, 23.3) and is lit; a corner is background
        assert_ne!(*img.get_pixel(20, 22), image::Rgb([24, 26, 30]));
        assert_eq!(*img.get_pixel(1, 1), image::Rgb([24, 26, 30]));
        // y is down: the apex (mesh y = 1) is near the top row of the triangle
        assert_eq!(camera.project([0.0, 1.0, 0.0]), [20.0, 10.0]);
    }
}
