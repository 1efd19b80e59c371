//! `include/edgelpr.h` is written by hand: this test holds it to the Rust side. Every
//! `extern "C"` function, `#[repr(C)]` struct and `EDGELPR_*` constant of
//! `capi/src/lib.rs` must be declared in the header with the same C types (and
//! nothing else may be declared), so a change on one side without the other fails here.

use std::collections::BTreeMap;

const RUST: &str = include_str!("../src/lib.rs");
const HEADER: &str = include_str!("../../include/edgelpr.h");

/// `a  b *  c` -> `a b*c`: one spelling per C type.
fn norm_c(t: &str) -> String {
    let t = t.split_whitespace().collect::<Vec<_>>().join(" ");
    t.replace(" *", "*").replace("* ", "*")
}

/// A Rust FFI type spelled as C.
fn rust_to_c(t: &str) -> String {
    let t = t.trim();
    if let Some(rest) = t.strip_prefix("*const ") {
        let inner = rust_to_c(rest);
        return if inner.ends_with('*') {
            format!("{inner}const*")
        } else {
            format!("const {inner}*")
        };
    }
    if let Some(rest) = t.strip_prefix("*mut ") {
        return format!("{}*", rust_to_c(rest));
    }
    match t {
        "usize" => "size_t".into(),
        "c_int" => "int".into(),
        "f32" => "float".into(),
        "c_char" => "char".into(),
        "()" => "void".into(),
        other => other.into(),
    }
}

fn strip_c_comments(s: &str) -> String {
    let mut out = String::new();
    let mut rest = s;
    while let Some(i) = rest.find("/*") {
        out.push_str(&rest[..i]);
        let j = rest[i..].find("*/").expect("unterminated comment") + i + 2;
        rest = &rest[j..];
    }
    out.push_str(rest);
    out.lines()
        .map(|l| l.split("//").next().unwrap())
        .collect::<Vec<_>>()
        .join("\n")
}

type Sig = (String, Vec<String>);

fn rust_functions() -> BTreeMap<String, Sig> {
    let mut m = BTreeMap::new();
    let mut rest = RUST;
    while let Some(i) = rest.find("extern \"C\" fn ") {
        rest = &rest[i + "extern \"C\" fn ".len()..];
        let open = rest.find('(').unwrap();
        let name = rest[..open].trim().to_string();
        let close = rest.find(')').unwrap();
        let params = rest[open + 1..close]
            .split(',')
            .map(str::trim)
            .filter(|p| !p.is_empty())
            .map(|p| norm_c(&rust_to_c(p.split_once(':').unwrap().1)))
            .collect();
        let brace = rest.find('{').unwrap();
        let ret = rest[close + 1..brace]
            .trim()
            .strip_prefix("->")
            .map_or("void".to_string(), |r| norm_c(&rust_to_c(r)));
        m.insert(name, (ret, params));
    }
    m
}

fn header_functions() -> BTreeMap<String, Sig> {
    let text = strip_c_comments(HEADER);
    let text: String = text
        .lines()
        .filter(|l| !l.trim_start().starts_with('#'))
        .collect::<Vec<_>>()
        .join("\n");
    let mut m = BTreeMap::new();
    for decl in text.split([';', '{', '}']) {
        let decl = decl.trim();
        let Some(open) = decl.find("edgelpr_") else {
            continue;
        };
        if decl.starts_with("typedef") || !decl.contains('(') {
            continue;
        }
        let paren = decl.find('(').unwrap();
        let name = decl[open..paren].trim().to_string();
        let ret = norm_c(&decl[..open]);
        let inner = &decl[paren + 1..decl.rfind(')').unwrap()];
        let params = if inner.trim() == "void" {
            Vec::new()
        } else {
            inner
                .split(',')
                .map(|p| {
                    let p = p.trim();
                    let cut = p
                        .rfind(|c: char| !(c.is_alphanumeric() || c == '_'))
                        .expect("parameter without a name");
                    norm_c(&p[..=cut])
                })
                .collect()
        };
        assert!(
            m.insert(name.clone(), (ret, params)).is_none(),
            "{name} declared twice"
        );
    }
    m
}

#[test]
fn every_function_is_declared_with_the_same_c_types() {
    let rust = rust_functions();
    let header = header_functions();
    assert!(
        rust.len() >= 28,
        "parsed only {} Rust functions",
        rust.len()
    );
    for (name, sig) in &rust {
        let h = header
            .get(name)
            .unwrap_or_else(|| panic!("{name} is exported but not declared in edgelpr.h"));
        assert_eq!(h, sig, "{name}: header (left) and Rust (right) differ");
    }
    for name in header.keys() {
        assert!(
            rust.contains_key(name),
            "{name} is declared in edgelpr.h but not exported"
        );
    }
}

#[test]
fn every_constant_has_the_same_value() {
    let mut rust = BTreeMap::new();
    for l in RUST.lines() {
        if let Some(rest) = l.trim().strip_prefix("pub const EDGELPR_") {
            let (name, value) = rest.split_once(':').unwrap();
            let value = value
                .split_once('=')
                .unwrap()
                .1
                .trim()
                .trim_end_matches(';');
            rust.insert(format!("EDGELPR_{name}"), value.parse::<i64>().unwrap());
        }
    }
    let mut header = BTreeMap::new();
    for l in HEADER.lines() {
        if let Some(rest) = l.trim().strip_prefix("#define EDGELPR_") {
            let mut it = rest.split_whitespace();
            let name = it.next().unwrap();
            let Some(value) = it.next() else { continue }; // include guard
            let v = value.trim_matches(|c| c == '(' || c == ')').parse::<i64>();
            header.insert(format!("EDGELPR_{name}"), v.unwrap());
        }
    }
    assert!(rust.len() >= 23, "parsed only {} constants", rust.len());
    assert_eq!(rust, header);
}

#[test]
fn every_repr_c_struct_has_the_same_fields() {
    let mut rust = BTreeMap::new();
    let mut rest = RUST;
    while let Some(i) = rest.find("\n#[repr(C)]") {
        rest = &rest[i + 1..];
        let s = rest.find("pub struct ").unwrap() + "pub struct ".len();
        let open = rest.find('{').unwrap();
        let name = rest[s..open].trim().to_string();
        let close = rest.find('}').unwrap();
        let fields: Vec<(String, String)> = rest[open + 1..close]
            .lines()
            .map(str::trim)
            .filter_map(|l| l.strip_prefix("pub "))
            .map(|l| {
                let (n, t) = l.trim_end_matches(',').split_once(':').unwrap();
                (n.trim().to_string(), norm_c(&rust_to_c(t)))
            })
            .collect();
        rust.insert(name, fields);
        rest = &rest[close..];
    }
    let text = strip_c_comments(HEADER);
    let mut header = BTreeMap::new();
    let mut rest = text.as_str();
    while let Some(i) = rest.find("typedef struct ") {
        rest = &rest[i + "typedef struct ".len()..];
        let Some(open) = rest.find('{').filter(|&o| o < rest.find(';').unwrap()) else {
            continue; // an opaque handle
        };
        let name = rest[..open].trim().to_string();
        let close = rest.find('}').unwrap();
        let fields: Vec<(String, String)> = rest[open + 1..close]
            .split(';')
            .map(str::trim)
            .filter(|f| !f.is_empty())
            .map(|f| {
                let cut = f.rfind(' ').unwrap();
                (f[cut + 1..].to_string(), norm_c(&f[..cut]))
            })
            .collect();
        header.insert(name, fields);
    }
    assert_eq!(rust.len(), 3, "{:?}", rust.keys());
    assert_eq!(rust, header);
}
