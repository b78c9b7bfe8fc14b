//! The checks a glTF upload passes before it is read: every accessor it names exists, morph
//! targets' positions fit their primitive, and no image points outside the upload.

use super::MeshError;

pub(super) fn gltf_err(message: impl Into<String>) -> MeshError {
    MeshError::Parse {
        format: "glTF",
        message: message.into(),
    }
}

/// Every accessor index a mesh primitive names (attributes, indices,
/// morph-target attributes) must exist.
pub(super) fn check_accessor_references(json: &serde_json::Value) -> Result<(), MeshError> {
    let count = json["accessors"].as_array().map_or(0, Vec::len);
    let check = |v: &serde_json::Value, what: &dyn Fn() -> String| -> Result<(), MeshError> {
        match v.as_u64() {
            Some(i) if (i as usize) < count => Ok(()),
            _ => Err(gltf_err(format!(
                "{} = {v} is not one of the {count} accessors",
                what()
            ))),
        }
    };
    // gltf's `Image::source` unwraps mimeType (with a bufferView) or uri
    for (i, image) in json["images"].as_array().into_iter().flatten().enumerate() {
        let ok = if image.get("bufferView").is_some() {
            image["mimeType"].is_string()
        } else {
            image["uri"].is_string()
        };
        if !ok {
            return Err(gltf_err(format!(
                "images[{i}] needs a uri, or a bufferView with a mimeType"
            )));
        }
    }
    for (m, mesh) in json["meshes"].as_array().into_iter().flatten().enumerate() {
        for (p, prim) in mesh["primitives"]
            .as_array()
            .into_iter()
            .flatten()
            .enumerate()
        {
            for (name, a) in prim["attributes"].as_object().into_iter().flatten() {
                check(a, &|| {
                    format!("meshes[{m}].primitives[{p}].attributes.{name}")
                })?;
            }
            if !prim["indices"].is_null() {
                check(&prim["indices"], &|| {
                    format!("meshes[{m}].primitives[{p}].indices")
                })?;
                // gltf's index reader has no arm for other component types
                let a = &json["accessors"][prim["indices"].as_u64().unwrap_or(0) as usize];
                let ct = a["componentType"].as_u64().unwrap_or(0);
                if !matches!(ct, 5121 | 5123 | 5125) || a["type"] != "SCALAR" {
                    return Err(gltf_err(format!(
                        "meshes[{m}].primitives[{p}].indices: accessor has componentType {ct} and type {}; indices are SCALAR unsigned byte, short or int (5121, 5123, 5125)",
                        a["type"]
                    )));
                }
            }
            if let Some(pos) = prim["attributes"]["POSITION"].as_u64() {
                let a = &json["accessors"][pos as usize];
                if a["componentType"] != 5126 || a["type"] != "VEC3" {
                    return Err(MeshError::Unsupported(format!(
                        "meshes[{m}].primitives[{p}].attributes.POSITION: accessor has componentType {} and type {}; positions must be VEC3 float (5126)",
                        a["componentType"], a["type"]
                    )));
                }
            }
            for (t, target) in prim["targets"].as_array().into_iter().flatten().enumerate() {
                for (name, a) in target.as_object().into_iter().flatten() {
                    check(a, &|| {
                        format!("meshes[{m}].primitives[{p}].targets[{t}].{name}")
                    })?;
                }
                check_target_positions(json, prim, (m, p, t))?;
            }
        }
    }
    Ok(())
}

/// A morph target's `POSITION` must be VEC3 float with one delta per vertex
/// of its primitive (glTF requires it; the reader would pad or misread).
pub(super) fn check_target_positions(
    json: &serde_json::Value,
    prim: &serde_json::Value,
    (m, p, t): (usize, usize, usize),
) -> Result<(), MeshError> {
    let Some(tp) = prim["targets"][t]["POSITION"].as_u64() else {
        return Ok(());
    };
    let a = &json["accessors"][tp as usize];
    if a["componentType"] != 5126 || a["type"] != "VEC3" {
        return Err(MeshError::Unsupported(format!(
            "meshes[{m}].primitives[{p}].targets[{t}].POSITION: accessor has componentType {} and type {}; morph target positions must be VEC3 float (5126)",
            a["componentType"], a["type"]
        )));
    }
    let vertices = prim["attributes"]["POSITION"]
        .as_u64()
        .map(|i| &json["accessors"][i as usize]["count"]);
    if let Some(v) = vertices
        && *v != a["count"]
    {
        return Err(gltf_err(format!(
            "meshes[{m}].primitives[{p}].targets[{t}].POSITION has {} entries but the primitive has {v} vertices",
            a["count"]
        )));
    }
    Ok(())
}

/// Images must be embedded too (a bufferView or a `data:` URI).
pub(super) fn check_images_embedded(gltf: &gltf::Gltf) -> Result<(), MeshError> {
    for image in gltf.images() {
        if let gltf::image::Source::Uri { uri, .. } = image.source()
            && !uri.starts_with("data:")
        {
            return Err(MeshError::Unsupported(format!(
                "images[{}] has uri '{}', which is not embedded; embed images (bufferView or data: URI), the service never reads files or URLs",
                image.index(),
                uri.chars().take(80).collect::<String>()
            )));
        }
    }
    Ok(())
}
