//! Wavefront OBJ import.
//!
//! Why not `tobj`: tobj renumbers vertices per object in first-use order, so
//! vertex `i` of its output is not the `i`-th `v` line of the file. Feature
//! indices (ICT-FaceKit ids, MediaPipe landmark ids, a scanner's own ids)
//! count `v` lines, and the service promises to answer in the uploaded order,
//! so this parser keeps the file's numbering: vertex `i` is the `i`-th `v`
//! line, across all objects and groups. Polygons are fan-triangulated;
//! negative (relative) indices, `v/vt/vn` corner forms and `\` line
//! continuations are understood; materials, groups and smoothing are ignored.

use super::{Mesh, MeshError, MeshLimits};

fn parse_err(line: usize, message: impl Into<String>) -> MeshError {
    MeshError::Parse {
        format: "OBJ",
        message: format!("line {line}: {}", message.into()),
    }
}

/// Resolves a 1-based (or negative, relative) OBJ index against `count`
/// elements seen so far.
fn resolve(token: &str, count: usize, line: usize, what: &str) -> Result<usize, MeshError> {
    let raw: i64 = token
        .parse()
        .map_err(|_| parse_err(line, format!("{what} index '{token}' is not an integer")))?;
    let idx = if raw > 0 {
        raw - 1
    } else if raw < 0 {
        count as i64 + raw
    } else {
        return Err(parse_err(
            line,
            format!("{what} index 0 is not valid (OBJ counts from 1)"),
        ));
    };
    if idx < 0 || idx as usize >= count {
        return Err(parse_err(
            line,
            format!("{what} index {raw} does not name one of the {count} {what}s defined so far"),
        ));
    }
    Ok(idx as usize)
}

/// Parses OBJ text. Limits are checked while reading, so a hostile file
/// cannot make the parser allocate past them.
///
/// # Errors
/// [`MeshError::Parse`] with the line number, or [`MeshError::TooLarge`].
pub fn parse(bytes: &[u8], limits: &MeshLimits) -> Result<Mesh, MeshError> {
    let text = std::str::from_utf8(bytes).map_err(|e| MeshError::Parse {
        format: "OBJ",
        message: format!("not UTF-8 text (byte {})", e.valid_up_to()),
    })?;
    let mut obj = ObjReader::default();
    let mut pending = String::new();
    for (lineno0, raw_line) in text.lines().enumerate() {
        let raw_line = raw_line.split('#').next().unwrap_or("");
        if let Some(stripped) = raw_line.trim_end().strip_suffix('\\') {
            pending.push_str(stripped);
            pending.push(' ');
            continue;
        }
        pending.push_str(raw_line);
        let line = std::mem::take(&mut pending);
        obj.line(&line, lineno0 + 1, limits)?;
    }
    Ok(obj.finish())
}

/// Room for one more of `what` when `len` are held and `limit` are allowed.
fn room(what: &'static str, len: usize, limit: usize) -> Result<(), MeshError> {
    if len >= limit {
        return Err(MeshError::TooLarge {
            what,
            count: len + 1,
            limit,
        });
    }
    Ok(())
}

/// An OBJ file read so far.
#[derive(Default)]
struct ObjReader {
    positions: Vec<[f64; 3]>,
    texcoords: Vec<[f32; 2]>,
    normals_seen: usize,
    triangles: Vec<[u32; 3]>,
    /// (vertex, texture coordinate) of every triangle corner that names one.
    corner_uv: Vec<(u32, u32)>,
    corners: Vec<(usize, Option<usize>)>,
}

impl ObjReader {
    /// One logical line (continuations joined, comment stripped).
    fn line(&mut self, line: &str, line_no: usize, limits: &MeshLimits) -> Result<(), MeshError> {
        let mut it = line.split_whitespace();
        let Some(tag) = it.next() else {
            return Ok(());
        };
        match tag {
            "v" => self.vertex(it, line_no, limits),
            "vt" => self.texcoord(line, line_no, limits),
            "vn" => {
                self.normals_seen += 1;
                Ok(())
            }
            "f" => self.face(it, line_no, limits),
            _ => Ok(()),
        }
    }

    fn vertex<'a>(
        &mut self,
        mut it: impl Iterator<Item = &'a str>,
        line_no: usize,
        limits: &MeshLimits,
    ) -> Result<(), MeshError> {
        room("vertices", self.positions.len(), limits.max_vertices)?;
        let mut p = [0.0f64; 3];
        for (k, slot) in p.iter_mut().enumerate() {
            let tok = it
                .next()
                .ok_or_else(|| parse_err(line_no, "a 'v' line needs x, y and z"))?;
            *slot = tok.parse().map_err(|_| {
                parse_err(line_no, format!("coordinate {k} '{tok}' is not a number"))
            })?;
        }
        // An optional w (or vertex colour) may follow; it is ignored.
        self.positions.push(p);
        Ok(())
    }

    /// A texture coordinate `u v` (a missing one is 0), flipped to glTF's
    /// convention: OBJ's v grows upward, glTF's downward.
    fn texcoord(
        &mut self,
        line: &str,
        line_no: usize,
        limits: &MeshLimits,
    ) -> Result<(), MeshError> {
        let mut uv = [0.0f32; 2];
        let names = ["u", "v"];
        for ((slot, tok), name) in uv
            .iter_mut()
            .zip(line.split_whitespace().skip(1))
            .zip(names)
        {
            *slot = tok
                .parse()
                .map_err(|_| parse_err(line_no, format!("bad 'vt' {name}")))?;
        }
        room(
            "texture coordinates",
            self.texcoords.len(),
            limits.max_vertices.saturating_mul(4),
        )?;
        self.texcoords.push([uv[0], 1.0 - uv[1]]);
        Ok(())
    }

    /// A face, fanned into triangles from its first corner.
    fn face<'a>(
        &mut self,
        it: impl Iterator<Item = &'a str>,
        line_no: usize,
        limits: &MeshLimits,
    ) -> Result<(), MeshError> {
        self.corners.clear();
        for tok in it {
            let mut parts = tok.split('/');
            let vi = resolve(
                parts.next().unwrap_or(""),
                self.positions.len(),
                line_no,
                "vertex",
            )?;
            let ti = match parts.next() {
                Some(t) if !t.is_empty() => Some(resolve(
                    t,
                    self.texcoords.len(),
                    line_no,
                    "texture coordinate",
                )?),
                _ => None,
            };
            if let Some(n) = parts.next()
                && !n.is_empty()
            {
                resolve(n, self.normals_seen, line_no, "normal")?;
            }
            self.corners.push((vi, ti));
        }
        let corners = &self.corners;
        if corners.len() < 3 {
            return Err(parse_err(
                line_no,
                format!(
                    "a face needs at least 3 corners, this one has {}",
                    corners.len()
                ),
            ));
        }
        for k in 1..corners.len() - 1 {
            room("triangles", self.triangles.len(), limits.max_triangles)?;
            let tri = [corners[0], corners[k], corners[k + 1]];
            self.triangles.push(tri.map(|c| c.0 as u32));
            for c in tri {
                if let Some(t) = c.1 {
                    self.corner_uv.push((c.0 as u32, t as u32));
                }
            }
        }
        Ok(())
    }

    /// The mesh: per vertex, the UV of the first corner that names it.
    fn finish(self) -> Mesh {
        let uvs = if self.texcoords.is_empty() || self.corner_uv.is_empty() {
            None
        } else {
            let mut uvs = vec![[f32::NAN; 2]; self.positions.len()];
            for (v, t) in self.corner_uv {
                let slot = &mut uvs[v as usize];
                if slot[0].is_nan() {
                    *slot = self.texcoords[t as usize];
                }
            }
            for uv in &mut uvs {
                if uv[0].is_nan() {
                    *uv = [0.0, 0.0];
                }
            }
            Some(uvs)
        };
        Mesh {
            positions: self.positions,
            triangles: self.triangles,
            uvs,
            morph_targets: Vec::new(),
        }
    }
}

/// Writes `mesh` with `positions` as OBJ text (1-based, one `v` line per
/// vertex in order, triangles as `f`).
pub fn write(mesh: &Mesh, positions: &[[f64; 3]]) -> String {
    use std::fmt::Write;
    let mut s = String::with_capacity(positions.len() * 40 + mesh.triangles.len() * 24);
    for p in positions {
        let _ = writeln!(s, "v {} {} {}", p[0], p[1], p[2]);
    }
    for t in &mesh.triangles {
        let _ = writeln!(s, "f {} {} {}", t[0] + 1, t[1] + 1, t[2] + 1);
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keeps_vertex_order_and_triangulates_quads() {
        let src = "o a\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\no b\nv 5 5 5\nf 1/1 2/2 3/3 4/4\nf -4 -3 -1\n";
        let m = parse(src.as_bytes(), &MeshLimits::default()).unwrap();
        assert_eq!(m.positions.len(), 5);
        assert_eq!(m.positions[4], [5.0, 5.0, 5.0]);
        assert_eq!(m.triangles, vec![[0, 1, 2], [0, 2, 3], [1, 2, 4]]);
        let uvs = m.uvs.unwrap();
        assert_eq!(uvs[2], [1.0, 0.0]);
    }

    #[test]
    fn errors_name_the_line() {
        let err = parse(b"v 0 0 0\nv 1 0 0\nf 1 2 7\n", &MeshLimits::default()).unwrap_err();
        assert!(err.to_string().contains("line 3"), "{err}");
        let err = parse(b"v 0 zero 0\n", &MeshLimits::default()).unwrap_err();
        assert!(err.to_string().contains("line 1"), "{err}");
    }

    #[test]
    fn limits_stop_reading() {
        let limits = MeshLimits {
            max_vertices: 2,
            max_triangles: 10,
        };
        let err = parse(b"v 0 0 0\nv 1 0 0\nv 0 1 0\n", &limits).unwrap_err();
        assert!(matches!(
            err,
            MeshError::TooLarge {
                what: "vertices",
                ..
            }
        ));
    }
}
