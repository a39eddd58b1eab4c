//! The workspace's shape, checked from its sources: processes depend on libraries only, and no
//! two modules of a crate import each other, directly or around a circle.

#[path = "common/files.rs"]
mod files;

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The workspace's members, and the crates it excludes to build on their own (the link):
/// directory → package name.
fn members() -> BTreeMap<String, String> {
    let root: toml::Value =
        toml::from_str(&std::fs::read_to_string(workspace().join("Cargo.toml")).unwrap()).unwrap();
    let listed = |key: &str| {
        root["workspace"]
            .get(key)
            .and_then(|v| v.as_array())
            .cloned()
    };
    listed("members")
        .unwrap()
        .into_iter()
        .chain(listed("exclude").unwrap_or_default())
        .map(|m| {
            let dir = m.as_str().unwrap().to_owned();
            let manifest: toml::Value = toml::from_str(
                &std::fs::read_to_string(workspace().join(&dir).join("Cargo.toml")).unwrap(),
            )
            .unwrap();
            let name = manifest["package"]["name"].as_str().unwrap().to_owned();
            (dir, name)
        })
        .collect()
}

#[test]
fn no_process_crate_depends_on_another() {
    let members = members();
    // A process crate is one with a process of its own, `src/main.rs`.
    let processes: BTreeSet<&String> = members
        .iter()
        .filter(|(dir, _)| workspace().join(dir).join("src/main.rs").is_file())
        .map(|(_, name)| name)
        .collect();
    assert!(processes.len() >= 5, "{processes:?}");
    for (dir, name) in &members {
        let manifest: toml::Value = toml::from_str(
            &std::fs::read_to_string(workspace().join(dir).join("Cargo.toml")).unwrap(),
        )
        .unwrap();
        let deps = manifest.get("dependencies").and_then(|d| d.as_table());
        for dep in deps.into_iter().flat_map(|d| d.keys()) {
            assert!(
                !processes.contains(dep),
                "{name} depends on {dep}, another process crate: move what it needs into a library"
            );
        }
    }
}

/// The crate's modules (file stems under src/, directories as one module) and, for each, the
/// other modules it names as `crate::<module>` or `super::<module>` at its top level.
fn module_imports(src: &Path) -> BTreeMap<String, BTreeSet<String>> {
    let all = files::files_under(src, &|p| p.extension().is_some_and(|e| e == "rs"));
    let module_of = |path: &Path| -> Option<String> {
        let rel = path.strip_prefix(src).unwrap();
        let first = rel.components().next()?.as_os_str().to_str()?.to_owned();
        let module = first.trim_end_matches(".rs").to_owned();
        (!["lib", "main", "bin"].contains(&module.as_str())).then_some(module)
    };
    let modules: BTreeSet<String> = all.iter().filter_map(|p| module_of(p)).collect();
    let mut imports: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for path in &all {
        let Some(from) = module_of(path) else {
            continue;
        };
        let text = std::fs::read_to_string(path).unwrap();
        // Tests inside a module may reach anywhere, and a doc link is no import: only the
        // module's own code counts.
        let code: String = text
            .split("#[cfg(test)]")
            .next()
            .unwrap_or_default()
            .lines()
            .filter(|l| !l.trim_start().starts_with("//"))
            .collect::<Vec<_>>()
            .join("\n");
        let entry = imports.entry(from.clone()).or_default();
        for prefix in ["crate::", "super::"] {
            for (i, _) in code.match_indices(prefix) {
                let rest = &code[i + prefix.len()..];
                let name: String = rest
                    .chars()
                    .take_while(|c| c.is_alphanumeric() || *c == '_')
                    .collect();
                if name != from && modules.contains(&name) {
                    entry.insert(name);
                }
            }
        }
    }
    imports
}

#[test]
fn no_modules_import_each_other_in_a_circle() {
    for dir in members().keys() {
        let imports = module_imports(&workspace().join(dir).join("src"));
        // Depth-first search; a module met again while on the path closes a circle.
        fn visit(
            m: &str,
            imports: &BTreeMap<String, BTreeSet<String>>,
            path: &mut Vec<String>,
            done: &mut BTreeSet<String>,
        ) -> Option<Vec<String>> {
            if let Some(at) = path.iter().position(|p| p == m) {
                let mut circle = path[at..].to_vec();
                circle.push(m.to_owned());
                return Some(circle);
            }
            if done.contains(m) {
                return None;
            }
            path.push(m.to_owned());
            for next in imports.get(m).into_iter().flatten() {
                if let Some(circle) = visit(next, imports, path, done) {
                    return Some(circle);
                }
            }
            path.pop();
            done.insert(m.to_owned());
            None
        }
        let mut done = BTreeSet::new();
        for m in imports.keys() {
            if let Some(circle) = visit(m, &imports, &mut Vec::new(), &mut done) {
                panic!(
                    "{dir}: modules import each other in a circle: {}",
                    circle.join(" → ")
                );
            }
        }
    }
}
