//! The module map in `docs/architecture.md` names every file of every
//! crate's `src/`, and names nothing that is not there; no module imports a
//! sibling that imports it back. That the crates only look down is the
//! compiler's to check (`Cargo.toml`): a lower crate cannot name a higher
//! one.

use std::collections::BTreeSet;
use std::path::Path;

/// The workspace's crates: (source folder from the root, name in module paths).
const CRATES: [(&str, &str); 5] = [
    ("crates/engine/src", "engine"),
    ("crates/vision/src", "vision"),
    ("crates/output/src", "output"),
    ("src", "visage"),
    ("crates/bench/src", "bench"),
];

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

/// Every file under each crate's `src/`, as (path from the workspace root,
/// full path, the crate's name).
fn source_files() -> Vec<(String, String, &'static str)> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let prefix = root.to_string_lossy().replace('\\', "/") + "/";
    let mut out = Vec::new();
    for (dir, name) in CRATES {
        let mut found = BTreeSet::new();
        files(&root.join(dir), &mut found);
        out.extend(found.into_iter().map(|p| {
            let rel = p.strip_prefix(&prefix).unwrap_or(&p).to_string();
            (rel, p, name)
        }));
    }
    out
}

#[test]
fn the_module_map_matches_the_tree() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let tree: BTreeSet<String> = source_files().into_iter().map(|(rel, _, _)| rel).collect();
    let map = std::fs::read_to_string(root.join("docs/architecture.md")).unwrap();
    let named: BTreeSet<String> = map
        .lines()
        .filter_map(|l| l.strip_prefix("| `"))
        .filter(|l| l.starts_with("src/") || l.starts_with("crates/"))
        .filter_map(|l| l.split('`').next())
        .map(str::to_string)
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
    // every crate is one the map's crate graph names
    for (dir, _) in CRATES {
        let dir = dir.trim_end_matches("/src").trim_end_matches("src");
        let dir = if dir.is_empty() { "visage" } else { dir };
        assert!(
            map.contains(&format!("**`{dir}`**")),
            "the crate graph does not name {dir}"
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

/// A module's path in crate `name` whose source folder is `dir`
/// (`crates/engine/src/deform/session/mod.rs` is
/// `engine::deform::session`; a crate root is the crate).
fn module_of(file: &str, dir: &str, name: &str) -> Vec<String> {
    let inner = file
        .strip_prefix(dir)
        .unwrap_or(file)
        .trim_start_matches('/')
        .trim_end_matches(".rs");
    let mut p: Vec<String> = std::iter::once(name.to_string())
        .chain(inner.split('/').map(str::to_string))
        .collect();
    if p.last()
        .is_some_and(|l| l == "mod" || l == "lib" || l == "main")
    {
        p.pop();
    }
    p
}

/// The modules `code` (of module `me`) names: `crate::a::b…` and
/// `super::x`, outside comments and test modules.
fn references(me: &[String], code: &str) -> Vec<Vec<String>> {
    let code = code.split("#[cfg(test)]").next().unwrap_or("");
    let mut out = Vec::new();
    for line in code.lines().filter(|l| !l.trim_start().starts_with("//")) {
        for (prefix, base) in [
            ("crate::", me[..1].to_vec()),
            ("super::", me[..me.len() - 1].to_vec()),
        ] {
            for (i, _) in line.match_indices(prefix) {
                let before = line[..i].chars().last();
                if before.is_some_and(|c| c.is_alphanumeric() || c == '_') {
                    continue;
                }
                let rest = &line[i + prefix.len()..];
                let mut path = base.clone();
                for seg in rest.split("::") {
                    let seg: String = seg
                        .chars()
                        .take_while(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || *c == '_')
                        .collect();
                    if seg.is_empty() {
                        break;
                    }
                    path.push(seg);
                }
                out.push(path);
            }
        }
    }
    out
}

#[test]
fn no_module_imports_one_that_imports_it_back() {
    // edges between sibling modules: a → b where a and b share a parent
    let mut edges: std::collections::BTreeMap<Vec<String>, BTreeSet<Vec<String>>> =
        Default::default();
    for (rel, f, name) in source_files() {
        if !rel.ends_with(".rs") {
            continue;
        }
        let dir = CRATES.iter().find(|c| c.1 == name).map_or("", |c| c.0);
        let me = module_of(&rel, dir, name);
        if me.len() < 2 {
            continue; // a crate root names its modules
        }
        let code = std::fs::read_to_string(&f).unwrap();
        for r in references(&me, &code) {
            let k = me.iter().zip(&r).take_while(|(a, b)| a == b).count();
            if k < me.len() && k < r.len() {
                edges
                    .entry(me[..=k].to_vec())
                    .or_default()
                    .insert(r[..=k].to_vec());
            }
        }
    }
    // depth-first search for a back edge
    fn visit(
        u: &Vec<String>,
        edges: &std::collections::BTreeMap<Vec<String>, BTreeSet<Vec<String>>>,
        state: &mut std::collections::BTreeMap<Vec<String>, u8>,
        stack: &mut Vec<Vec<String>>,
    ) -> Option<Vec<Vec<String>>> {
        state.insert(u.clone(), 1);
        stack.push(u.clone());
        for v in edges.get(u).into_iter().flatten() {
            match state.get(v) {
                Some(1) => {
                    let at = stack.iter().position(|s| s == v).unwrap_or(0);
                    return Some(stack[at..].to_vec());
                }
                Some(_) => {}
                None => {
                    if let Some(c) = visit(v, edges, state, stack) {
                        return Some(c);
                    }
                }
            }
        }
        stack.pop();
        state.insert(u.clone(), 2);
        None
    }
    let mut state: std::collections::BTreeMap<Vec<String>, u8> = Default::default();
    for u in edges.keys() {
        if !state.contains_key(u) {
            let cycle = visit(u, &edges, &mut state, &mut Vec::new());
            assert!(cycle.is_none(), "an import cycle: {cycle:?}");
        }
    }
}
