//! The layering of each crate's modules, read from its sources: no import
//! loops between sibling modules, and `embed-server`'s families never reach
//! up into the service, the HTTP layer or the registry — so a new family is
//! its own folder plus one line in `registry.rs`.
//!
//! A module's edges are the `crate::`, `super::`, `self::` and child-module
//! paths in its `use` statements and code (test modules and comments
//! excluded). An edge from `a::b::x` to `a::c::y` is the sibling edge
//! `a::b -> a::c`; re-exports (`pub use`) are followed to where the item is
//! defined. A parent's own items may use its children (a `mod.rs` that
//! dispatches), so edges out of a parent's own items do not count towards a
//! loop; a parent that is only declarations and re-exports has none anyway.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use promptlam_tests::workspace_root;

type ModPath = Vec<String>;

/// One crate's modules: the source of each (test modules and comments
/// removed) and what each re-exports.
struct Crate {
    sources: BTreeMap<ModPath, String>,
    reexports: BTreeMap<ModPath, BTreeMap<String, ModPath>>,
}

/// `src/a/b.rs` and `src/a/b/mod.rs` are `a::b`; `lib.rs` is the root.
/// Binaries (`src/bin`, `main.rs`) are not part of the library's layering.
fn read_crate(src: &Path) -> Crate {
    let mut sources = BTreeMap::new();
    let mut stack = vec![src.to_path_buf()];
    while let Some(dir) = stack.pop() {
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            let rel = path.strip_prefix(src).unwrap();
            if path.is_dir() {
                if rel != Path::new("bin") {
                    stack.push(path);
                }
                continue;
            }
            if path.extension().is_none_or(|e| e != "rs") || rel == Path::new("main.rs") {
                continue;
            }
            let mut module: ModPath = rel
                .with_extension("")
                .iter()
                .map(|c| c.to_string_lossy().into_owned())
                .collect();
            if matches!(module.last().map(String::as_str), Some("mod" | "lib")) {
                module.pop();
            }
            sources.insert(module, strip(&std::fs::read_to_string(&path).unwrap()));
        }
    }
    let mut krate = Crate {
        sources,
        reexports: BTreeMap::new(),
    };
    let mut reexports = BTreeMap::new();
    for (module, source) in &krate.sources {
        for (public, tree) in use_statements(source) {
            if !public {
                continue;
            }
            for path in expand(&tree) {
                if krate.is_module_path(module, &path)
                    && let Some(name) = path.last()
                {
                    reexports
                        .entry(module.clone())
                        .or_insert_with(BTreeMap::new)
                        .insert(name.clone(), path);
                }
            }
        }
    }
    krate.reexports = reexports;
    krate
}

/// Drops comments, the insides of string and char literals, and everything
/// from the first `#[cfg(test)]` on (test modules sit at the end of a file
/// here).
fn strip(source: &str) -> String {
    let code = source.split("#[cfg(test)]").next().unwrap_or("");
    let b = code.as_bytes();
    let mut out = String::with_capacity(code.len());
    let mut i = 0;
    while i < b.len() {
        let rest = &code[i..];
        if rest.starts_with("//") {
            i += rest.find('\n').unwrap_or(rest.len());
        } else if rest.starts_with("/*") {
            i += rest.find("*/").map_or(rest.len(), |e| e + 2);
        } else if rest.starts_with("r#\"") || rest.starts_with("r\"") {
            let hashes = rest[1..].bytes().take_while(|&c| c == b'#').count();
            let close = format!("\"{}", "#".repeat(hashes));
            let body = 2 + hashes;
            i += body
                + rest[body..]
                    .find(&close)
                    .map_or(rest.len() - body, |e| e + close.len());
            out.push_str("\"\"");
        } else if b[i] == b'"' {
            let mut j = i + 1;
            while j < b.len() && b[j] != b'"' {
                j += if b[j] == b'\\' { 2 } else { 1 };
            }
            i = j + 1;
            out.push_str("\"\"");
        } else if b[i] == b'\'' && (b.get(i + 1) == Some(&b'\\') || b.get(i + 2) == Some(&b'\'')) {
            // A char literal (not a lifetime).
            let end = rest[1..].find('\'').map_or(rest.len(), |e| e + 2);
            i += end.max(3);
            out.push_str("' '");
        } else {
            let c = rest.chars().next().unwrap_or(' ');
            out.push(c);
            i += c.len_utf8();
        }
    }
    out
}

/// Every `use` statement: whether it is a re-export, and its tree.
fn use_statements(source: &str) -> Vec<(bool, String)> {
    let mut out = Vec::new();
    let mut rest = source;
    while let Some(at) = find_word(rest, "use") {
        let before = rest[..at].trim_end();
        let public = ["pub", "pub(crate)", "pub(super)"]
            .iter()
            .any(|p| before.ends_with(p));
        let after = &rest[at + 3..];
        let Some(end) = after.find(';') else { break };
        out.push((public, after[..end].trim().to_string()));
        rest = &after[end..];
    }
    out
}

/// The byte offset of `word` standing alone (not inside an identifier).
fn find_word(text: &str, word: &str) -> Option<usize> {
    let bytes = text.as_bytes();
    let ident = |b: u8| b.is_ascii_alphanumeric() || b == b'_';
    let mut from = 0;
    while let Some(i) = text[from..].find(word) {
        let at = from + i;
        let end = at + word.len();
        if (at == 0 || !ident(bytes[at - 1])) && (end == bytes.len() || !ident(bytes[end])) {
            return Some(at);
        }
        from = end;
    }
    None
}

/// The paths a use tree names: `a::{b, c::{d, e as f}}` is `a::b`,
/// `a::c::d`, `a::c::e` (globs keep their prefix).
fn expand(tree: &str) -> Vec<Vec<String>> {
    // Drop `as name` renames and whitespace, keeping punctuation after them.
    let mut cleaned = String::new();
    let mut words = tree.split_whitespace();
    while let Some(word) = words.next() {
        if word == "as" {
            if let Some(renamed) = words.next() {
                cleaned.push_str(
                    renamed.trim_start_matches(|c: char| c.is_alphanumeric() || c == '_'),
                );
            }
        } else {
            cleaned.push_str(word);
        }
    }
    let mut out = Vec::new();
    expand_into(&cleaned, &[], &mut out);
    out
}

fn expand_into(tree: &str, prefix: &[String], out: &mut Vec<Vec<String>>) {
    let (head, group) = match tree.find('{') {
        Some(open) if tree.ends_with('}') => (&tree[..open], Some(&tree[open + 1..tree.len() - 1])),
        _ => (tree, None),
    };
    let mut path = prefix.to_vec();
    path.extend(
        head.split("::")
            .filter(|s| !s.is_empty() && *s != "*")
            .map(str::to_string),
    );
    match group {
        None => out.push(path),
        Some(group) => {
            for part in split_top(group) {
                if part == "self" {
                    out.push(path.clone());
                } else {
                    expand_into(part, &path, out);
                }
            }
        }
    }
}

/// `a, b::{c, d}, e` at brace depth 0.
fn split_top(group: &str) -> Vec<&str> {
    let (mut parts, mut depth, mut start) = (Vec::new(), 0, 0);
    for (i, c) in group.char_indices() {
        match c {
            '{' => depth += 1,
            '}' => depth -= 1,
            ',' if depth == 0 => {
                parts.push(&group[start..i]);
                start = i + 1;
            }
            _ => {}
        }
    }
    parts.push(&group[start..]);
    parts.into_iter().filter(|p| !p.is_empty()).collect()
}

/// Paths in code: `crate::a::b`, `super::x`, `child::y` (identifiers joined
/// by `::`, not preceded by `::`).
fn code_paths(source: &str) -> Vec<Vec<String>> {
    let bytes = source.as_bytes();
    let ident = |b: u8| b.is_ascii_alphanumeric() || b == b'_';
    let mut out = Vec::new();
    let mut i = 0;
    while i < bytes.len() {
        if !ident(bytes[i]) || (i > 0 && (ident(bytes[i - 1]) || bytes[i - 1] == b':')) {
            i += 1;
            continue;
        }
        let mut path = Vec::new();
        let mut j = i;
        loop {
            let start = j;
            while j < bytes.len() && ident(bytes[j]) {
                j += 1;
            }
            path.push(source[start..j].to_string());
            if source[j..].starts_with("::") && j + 2 < bytes.len() && ident(bytes[j + 2]) {
                j += 2;
            } else {
                break;
            }
        }
        if path.len() > 1 {
            out.push(path);
        }
        i = j.max(i + 1);
    }
    out
}

impl Crate {
    /// Whether `path`, written in `module`, starts at a module of this crate.
    fn is_module_path(&self, module: &ModPath, path: &[String]) -> bool {
        match path.first().map(String::as_str) {
            Some("crate" | "super" | "self") => true,
            Some(first) => {
                let mut child = module.clone();
                child.push(first.to_string());
                self.sources.contains_key(&child)
            }
            None => false,
        }
    }

    /// The module `path` (written in `module`) lands in, following
    /// re-exports to the defining module.
    fn resolve(&self, module: &ModPath, path: &[String], depth: usize) -> Option<ModPath> {
        if !self.is_module_path(module, path) {
            return None;
        }
        let mut at: ModPath = module.clone();
        let mut rest = path;
        match rest[0].as_str() {
            "crate" => {
                at.clear();
                rest = &rest[1..];
            }
            _ => {
                while let Some(first) = rest.first() {
                    match first.as_str() {
                        "super" => {
                            at.pop();
                        }
                        "self" => {}
                        _ => break,
                    }
                    rest = &rest[1..];
                }
            }
        }
        while let Some(name) = rest.first() {
            let mut next = at.clone();
            next.push(name.clone());
            if !self.sources.contains_key(&next) {
                break;
            }
            at = next;
            rest = &rest[1..];
        }
        if depth < 8
            && let Some(item) = rest.first()
            && let Some(target) = self.reexports.get(&at).and_then(|r| r.get(item))
        {
            return self.resolve(&at, target, depth + 1);
        }
        Some(at)
    }

    /// Every `(module, target module, path)` the sources name.
    fn references(&self) -> Vec<(ModPath, ModPath, String)> {
        let mut out = Vec::new();
        for (module, source) in &self.sources {
            let mut paths = Vec::new();
            for (public, tree) in use_statements(source) {
                if !public {
                    paths.extend(expand(&tree));
                }
            }
            paths.extend(code_paths(&without_uses(source)));
            for path in paths {
                if let Some(target) = self.resolve(module, &path, 0)
                    && &target != module
                {
                    out.push((module.clone(), target, path.join("::")));
                }
            }
        }
        out
    }

    /// Sibling edges (`from -> to`, at their common parent) with the paths
    /// behind each. A parent's own items are `parent::<self>`.
    fn edges(&self) -> BTreeMap<(ModPath, ModPath), BTreeSet<String>> {
        let mut edges: BTreeMap<(ModPath, ModPath), BTreeSet<String>> = BTreeMap::new();
        for (module, target, path) in self.references() {
            let common = module
                .iter()
                .zip(&target)
                .take_while(|(a, b)| a == b)
                .count();
            let side = |m: &ModPath| -> ModPath {
                if m.len() > common {
                    m[..=common].to_vec()
                } else {
                    let mut own = m.clone();
                    own.push("<self>".into());
                    own
                }
            };
            let (from, to) = (side(&module), side(&target));
            if from != to && from.last().is_none_or(|l| l != "<self>") {
                edges.entry((from, to)).or_default().insert(path);
            }
        }
        edges
    }
}

fn without_uses(source: &str) -> String {
    let mut out = String::with_capacity(source.len());
    let mut rest = source;
    while let Some(at) = find_word(rest, "use") {
        out.push_str(&rest[..at]);
        match rest[at..].find(';') {
            Some(end) => rest = &rest[at + end + 1..],
            None => {
                rest = "";
                break;
            }
        }
    }
    out.push_str(rest);
    out
}

/// The import loops: strongly connected groups of more than one module,
/// each with its edges and the paths behind them.
fn loops(krate: &Crate) -> Vec<String> {
    let edges = krate.edges();
    let mut graph: BTreeMap<&ModPath, Vec<&ModPath>> = BTreeMap::new();
    for (from, to) in edges.keys() {
        graph.entry(from).or_default().push(to);
        graph.entry(to).or_default();
    }
    let reaches = |from: &ModPath| -> BTreeSet<ModPath> {
        let mut seen = BTreeSet::new();
        let mut todo = vec![from];
        while let Some(m) = todo.pop() {
            for next in &graph[m] {
                if seen.insert((*next).clone()) {
                    todo.push(next);
                }
            }
        }
        seen
    };
    let reach: BTreeMap<&ModPath, BTreeSet<ModPath>> =
        graph.keys().map(|m| (*m, reaches(m))).collect();
    let mut reported = BTreeSet::new();
    let mut out = Vec::new();
    for m in graph.keys() {
        if reported.contains(*m) || !reach[m].contains(*m) {
            continue;
        }
        let group: BTreeSet<ModPath> = reach[m]
            .iter()
            .filter(|o| reach[o].contains(*m))
            .cloned()
            .collect();
        let mut text = format!(
            "loop: {}",
            group
                .iter()
                .map(|g| g.join("::"))
                .collect::<Vec<_>>()
                .join(", ")
        );
        for ((from, to), why) in &edges {
            if group.contains(from) && group.contains(to) {
                text += &format!(
                    "\n  {} -> {} via {}",
                    from.join("::"),
                    to.join("::"),
                    why.iter().cloned().collect::<Vec<_>>().join(", ")
                );
            }
        }
        reported.extend(group);
        out.push(text);
    }
    out
}

fn crate_src(name: &str) -> std::path::PathBuf {
    workspace_root().join(name).join("src")
}

#[test]
fn no_crate_has_an_import_loop() {
    for name in ["embed-server", "trainer", "env"] {
        let krate = read_crate(&crate_src(name));
        assert!(
            krate.sources.len() > 10,
            "{name}: {} modules",
            krate.sources.len()
        );
        let found = loops(&krate);
        assert!(found.is_empty(), "{name}:\n{}", found.join("\n"));
    }
}

#[test]
fn families_never_reach_the_service_http_or_registry() {
    let krate = read_crate(&crate_src("embed-server"));
    let above = ["service", "http", "queue", "state", "serve", "registry"];
    let mut bad = Vec::new();
    for ((from, to), why) in krate.edges() {
        if from.first().is_some_and(|f| f == "models")
            && to.first().is_some_and(|t| above.contains(&t.as_str()))
        {
            bad.push(format!("{} -> {}: {why:?}", from.join("::"), to.join("::")));
        }
    }
    assert!(bad.is_empty(), "{}", bad.join("\n"));
    // The vocabulary is in its own modules: `models/mod.rs` only declares
    // and re-exports, so it imports no family.
    let own: Vec<&str> = krate.sources[&vec!["models".to_string()]]
        .split(';')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .filter(|s| {
            !(s.starts_with("mod ")
                || s.starts_with("pub mod ")
                || s.starts_with("pub(crate) mod ")
                || s.starts_with("pub use ")
                || s.starts_with("pub(crate) use "))
        })
        .collect();
    assert!(
        own.is_empty(),
        "models/mod.rs holds more than declarations: {own:?}"
    );
}

/// Outside `models`, only the registry names a family: the service, the
/// HTTP layer and the rest use the vocabulary (`family`, `error`, ...).
#[test]
fn only_the_registry_names_a_family() {
    let krate = read_crate(&crate_src("embed-server"));
    let vocabulary = ["family", "error", "checkpoint"];
    let mut bad = Vec::new();
    for (module, target, path) in krate.references() {
        let outside = module
            .first()
            .is_some_and(|m| m != "models" && m != "registry");
        if outside
            && target.first().is_some_and(|t| t == "models")
            && target
                .get(1)
                .is_some_and(|t| !vocabulary.contains(&t.as_str()))
        {
            bad.push(format!(
                "{} -> {} via {path}",
                module.join("::"),
                target.join("::")
            ));
        }
    }
    assert!(bad.is_empty(), "{}", bad.join("\n"));
}

/// The checker finds a loop it is shown, through `super::` and re-exports.
#[test]
fn a_planted_loop_is_found() {
    let dir = std::env::temp_dir().join(format!("module-graph-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("models")).unwrap();
    let write = |rel: &str, text: &str| std::fs::write(dir.join(rel), text).unwrap();
    write("lib.rs", "pub mod models;\npub mod service;\n");
    write(
        "models/mod.rs",
        "mod a;\nmod b;\npub use a::Alpha;\npub use b::{Beta, make};\n",
    );
    write("models/a.rs", "use super::Beta;\npub struct Alpha(Beta);\n");
    write(
        "models/b.rs",
        "pub struct Beta;\npub fn make() -> super::Alpha { super::Alpha(Beta) }\n// use crate::service::X;\n",
    );
    write(
        "service.rs",
        "use crate::models::{self, Alpha};\npub struct S;\n",
    );
    let krate = read_crate(&dir);
    let found = loops(&krate);
    assert_eq!(found.len(), 1, "{found:?}");
    assert!(
        found[0].starts_with("loop: models::a, models::b"),
        "{}",
        found[0]
    );
    assert!(
        found[0].contains("models::b -> models::a via super::Alpha"),
        "{}",
        found[0]
    );
    // A commented-out path is no edge; service -> models is one, not a loop.
    assert!(
        krate
            .edges()
            .keys()
            .all(|(from, to)| !(from[0] == "models" && to[0] == "service"))
    );
    assert!(
        krate
            .edges()
            .contains_key(&(vec!["service".into()], vec!["models".into()]))
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
