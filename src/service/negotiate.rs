//! `Accept` negotiation for frame outputs.

/// Output formats of a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Output {
    /// `application/json`
    Json,
    /// `application/octet-stream`: little-endian f32 x, y, z per vertex.
    Binary,
    /// `model/gltf-binary`
    Glb,
}

/// Media types offered, in preference order.
pub const OFFERED: [(&str, Output); 3] = [
    ("application/json", Output::Json),
    ("application/octet-stream", Output::Binary),
    ("model/gltf-binary", Output::Glb),
];

/// The same formats with GLB first (the default of whole clips).
pub const OFFERED_GLB_FIRST: [(&str, Output); 3] = [
    ("model/gltf-binary", Output::Glb),
    ("application/json", Output::Json),
    ("application/octet-stream", Output::Binary),
];

/// Picks the output for an `Accept` header (absent or empty: JSON). Returns
/// `None` when nothing offered is acceptable.
pub fn choose(accept: Option<&str>) -> Option<Output> {
    choose_from(accept, &OFFERED)
}

/// Picks from `offered` (in preference order; the first is the default and
/// wins ties between wildcards).
pub fn choose_from(accept: Option<&str>, offered: &[(&str, Output)]) -> Option<Output> {
    let Some(accept) = accept.map(str::trim).filter(|a| !a.is_empty()) else {
        return offered.first().map(|o| o.1);
    };
    let mut best: Option<(f32, usize, Output)> = None;
    for item in accept.split(',') {
        let mut parts = item.split(';');
        let ty = parts.next().unwrap_or("").trim().to_ascii_lowercase();
        let mut q = 1.0f32;
        for p in parts {
            if let Some(v) = p.trim().strip_prefix("q=") {
                q = v.trim().parse().unwrap_or(0.0);
            }
        }
        if q <= 0.0 {
            continue;
        }
        for (rank, (name, out)) in offered.iter().enumerate() {
            let (major, _) = name.split_once('/').unwrap_or((name, ""));
            let matches = ty == *name || ty == "*/*" || ty == format!("{major}/*");
            // exact matches beat wildcards at equal q
            let specificity = if ty == *name { 0 } else { 10 } + rank;
            if matches && best.is_none_or(|b| q > b.0 || (q == b.0 && specificity < b.1)) {
                best = Some((q, specificity, *out));
            }
        }
    }
    best.map(|b| b.2)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn picks_by_quality_and_specificity() {
        assert_eq!(choose(None), Some(Output::Json));
        assert_eq!(choose(Some("*/*")), Some(Output::Json));
        assert_eq!(
            choose(Some("application/octet-stream")),
            Some(Output::Binary)
        );
        assert_eq!(
            choose(Some("model/gltf-binary, application/json;q=0.5")),
            Some(Output::Glb)
        );
        assert_eq!(
            choose(Some("application/*;q=0.9, model/gltf-binary;q=0.1")),
            Some(Output::Json)
        );
        assert_eq!(choose(Some("text/html")), None);
        assert_eq!(choose(Some("application/json;q=0")), None);
        assert_eq!(choose_from(None, &OFFERED_GLB_FIRST), Some(Output::Glb));
        assert_eq!(
            choose_from(Some("*/*"), &OFFERED_GLB_FIRST),
            Some(Output::Glb)
        );
    }
}
