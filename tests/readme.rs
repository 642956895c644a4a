//! The README's "From Rust" block is the crate documentation's doctest, which runs: the
//! visible lines of one are the lines of the other.

#[test]
fn the_readme_shows_the_crate_doctest() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let lib = std::fs::read_to_string(root.join("src/lib.rs")).unwrap();
    let doc: Vec<&str> = lib
        .lines()
        .filter_map(|l| l.strip_prefix("//!"))
        .map(|l| l.strip_prefix(' ').unwrap_or(l))
        .collect();
    let start = doc.iter().position(|l| *l == "```").unwrap() + 1;
    let end = start + doc[start..].iter().position(|l| *l == "```").unwrap();
    let visible: Vec<&str> = doc[start..end]
        .iter()
        .filter(|l| !l.starts_with("# ") && **l != "#")
        .copied()
        .collect();
    let readme = std::fs::read_to_string(root.join("README.md")).unwrap();
    let block: Vec<&str> = readme
        .split("## From Rust")
        .nth(1)
        .expect("a From Rust section")
        .split("```rust")
        .nth(1)
        .expect("a rust block")
        .split("```")
        .next()
        .unwrap()
        .trim_matches('\n')
        .lines()
        .collect();
    assert_eq!(block, visible, "README block vs src/lib.rs doctest");
}
