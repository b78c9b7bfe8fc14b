//! The module map in `docs/architecture.md` names every folder and file of
//! `src/`, and names nothing that is not there.

use std::collections::BTreeSet;
use std::path::Path;

fn files(dir: &Path, out: &mut BTreeSet<String>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            files(&path, out);
        } else {
            out.insert(path.to_string_lossy().replace('\\', "/"));
        }
    }
}

#[test]
fn the_module_map_matches_the_tree() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut found = BTreeSet::new();
    files(&root.join("src"), &mut found);
    let prefix = root.to_string_lossy().replace('\\', "/") + "/";
    let tree: BTreeSet<String> = found
        .iter()
        .map(|p| p.strip_prefix(&prefix).unwrap_or(p).to_string())
        .collect();
    let map = std::fs::read_to_string(root.join("docs/architecture.md")).unwrap();
    let named: BTreeSet<String> = map
        .lines()
        .filter_map(|l| l.strip_prefix("| `src/"))
        .filter_map(|l| l.split('`').next())
        .map(|p| format!("src/{p}"))
        .collect();
    let missing: Vec<_> = tree.difference(&named).collect();
    let stale: Vec<_> = named.difference(&tree).collect();
    assert!(
        missing.is_empty(),
        "docs/architecture.md does not name {missing:?}"
    );
    assert!(
        stale.is_empty(),
        "docs/architecture.md names files that are gone: {stale:?}"
    );
    // every folder is a layer the map's list names
    for dir in ["engine", "track", "output", "samples", "service", "tools"] {
        assert!(
            map.contains(&format!("**`{dir}/`**")),
            "the layer list does not name {dir}/"
        );
    }
}

#[test]
fn the_library_root_points_at_the_map_instead_of_repeating_it() {
    let lib =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("src/lib.rs")).unwrap();
    assert!(lib.contains("docs/architecture.md"));
    assert!(
        lib.lines().count() < 40,
        "src/lib.rs should hold the layers only"
    );
}
