//! A small software renderer: z-buffered, Lambert-shaded triangles with a
//! surface texture, to an RGB image.
//!
//! Used for the built-in sample video: the texture is a function of the
//! *rest* position of each surface point (interpolated barycentrically), so
//! it moves with the skin when the mesh deforms and a tracker can follow it.
//! Projection is a sample camera ([`SampleCamera`]): orthographic,
//! looking down −Z from +Z, image y down.

use crate::mesh::Mesh;
use crate::sample::SampleCamera;
use image::RgbImage;

/// Surface colour (linear 0–1 RGB) at a rest position.
pub type Texture<'a> = &'a (dyn Fn([f64; 3]) -> [f32; 3] + Sync);

/// Renders `mesh` at `positions` (upload order, mesh units) into a
/// image through `camera` (its size is the image's).
pub fn render(
    mesh: &Mesh,
    positions: &[[f64; 3]],
    texture: Texture<'_>,
    camera: &SampleCamera,
) -> RgbImage {
    let (w, h) = (camera.width as usize, camera.height as usize);
    let mut depth = vec![f64::NEG_INFINITY; w * h];
    let mut img = RgbImage::from_pixel(camera.width, camera.height, image::Rgb([24, 26, 30]));
    let normals = mesh.vertex_normals(positions);
    let light = crate::geom::normalize_or([-0.35, 0.45, 1.0], [0.0, 0.0, 1.0]);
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
                let lambert = crate::geom::dot(crate::geom::normalize_or(n, [0.0, 0.0, 1.0]), light)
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

    #[test]
    fn renders_the_face_in_front_of_the_background() {
        let face = crate::sample::SampleFace::procedural(3000);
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
}
