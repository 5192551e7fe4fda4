//! PLY files from the header grammar: any encoding, elements before and after `vertex`, every scalar and
//! list type, counts from tiny to past u64, and a body that mostly matches the header (so that the reader
//! gets past the header checks and into the body).

use super::rng::{Rng, count_text};

const SCALARS: &[&str] =
    &["char", "uchar", "short", "ushort", "int", "uint", "float", "double", "int8", "uint8", "float64", "float32"];
const INTEGERS: &[&str] = &["char", "uchar", "short", "ushort", "int", "uint", "uint8", "int32"];

/// A property type, now and then one that is not (or, for a list count, not an integer).
fn scalar(rng: &mut Rng, allowed: &[&'static str]) -> &'static str {
    if rng.chance(2) { rng.pick(&["quad", "float", "double", "int64", ""]) } else { rng.pick(allowed) }
}
const ENCODINGS: &[&str] = &["ascii", "binary_little_endian", "binary_big_endian", "binary", "ASCII"];

enum Property {
    Scalar { ty: &'static str, name: String },
    List { count: &'static str, item: &'static str },
}

struct Element {
    name: &'static str,
    count: String,
    properties: Vec<Property>,
}

fn size_of(ty: &str) -> usize {
    match ty {
        "char" | "uchar" | "int8" | "uint8" => 1,
        "short" | "ushort" => 2,
        "double" | "float64" => 8,
        _ => 4,
    }
}

fn element(rng: &mut Rng, name: &'static str) -> Element {
    let mut properties = Vec::new();
    if name == "vertex" && rng.chance(90) {
        for axis in ["x", "y", "z"] {
            properties.push(Property::Scalar { ty: scalar(rng, SCALARS), name: axis.into() });
        }
    }
    for _ in 0..rng.below(4) {
        let p = if rng.chance(30) {
            Property::List { count: scalar(rng, INTEGERS), item: scalar(rng, SCALARS) }
        } else {
            Property::Scalar {
                ty: scalar(rng, SCALARS),
                name: rng.pick(&["x", "y", "z", "nx", "red", "id"]).to_string(),
            }
        };
        properties.insert(rng.below(properties.len() + 1), p);
    }
    // Now and then a cloud large enough that the memory bound, not the fixed allowance, is what holds.
    let count =
        if name == "vertex" && rng.chance(5) { (1000 + rng.below(20_000)).to_string() } else { count_text(rng) };
    Element { name, count, properties }
}

/// A PLY file, in `encoding` nine times out of ten when one is given.
pub fn generate(rng: &mut Rng, encoding: Option<&'static str>) -> Vec<u8> {
    let encoding = match encoding {
        Some(e) if rng.chance(90) => e,
        _ => rng.pick(ENCODINGS),
    };
    let eol = if rng.chance(20) { "\r\n" } else { "\n" };
    let mut elements: Vec<Element> = (0..rng.below(3))
        .map(|_| {
            let name = rng_name(rng);
            element(rng, name)
        })
        .collect();
    if rng.chance(95) {
        let at = rng.below(elements.len() + 1);
        elements.insert(at, element(rng, "vertex"));
    }
    let mut out = format!("ply{eol}format {encoding} 1.0{eol}");
    if rng.chance(20) {
        out += &format!("comment fuzz{eol}obj_info {}{eol}", "w".repeat(rng.below(300)));
    }
    for e in &elements {
        out += &format!("element {} {}{eol}", e.name, e.count);
        for p in &e.properties {
            out += &match p {
                Property::Scalar { ty, name } => format!("property {ty} {name}{eol}"),
                Property::List { count, item } => format!("property list {count} {item} idx{eol}"),
            };
        }
    }
    out += &format!("end_header{eol}");
    let mut bytes = out.into_bytes();
    let binary = encoding.starts_with("binary_");
    let little = encoding == "binary_little_endian";
    for e in &elements {
        // Write as many instances as the count says when it is small, a few otherwise.
        let n = match e.count.trim().parse::<u64>() {
            Ok(c) if c <= 30_000 && rng.chance(90) => c as usize,
            Ok(c) => c.min(1 + rng.below(8) as u64) as usize,
            Err(_) => rng.below(3),
        };
        for _ in 0..n {
            for p in &e.properties {
                match p {
                    Property::Scalar { ty, .. } => value(rng, &mut bytes, ty, binary, little),
                    Property::List { count, item } => {
                        let len = if rng.chance(85) { rng.below(5) as u64 } else { rng.pick(super::rng::EDGE_COUNTS) };
                        integer(&mut bytes, count, len, binary, little);
                        for _ in 0..len.min(6) {
                            value(rng, &mut bytes, item, binary, little);
                        }
                    }
                }
            }
            if !binary {
                bytes.extend_from_slice(eol.as_bytes());
            }
        }
    }
    bytes
}

fn rng_name(rng: &mut Rng) -> &'static str {
    rng.pick(&["face", "edge", "empty", "vertex", "material"])
}

fn integer(out: &mut Vec<u8>, ty: &str, v: u64, binary: bool, little: bool) {
    if !binary {
        out.extend_from_slice(format!("{v} ").as_bytes());
        return;
    }
    let le = v.to_le_bytes();
    let n = size_of(ty);
    if little {
        out.extend_from_slice(&le[..n]);
    } else {
        out.extend(le[..n].iter().rev());
    }
}

fn value(rng: &mut Rng, out: &mut Vec<u8>, ty: &str, binary: bool, little: bool) {
    let v = rng.float();
    if !binary {
        let text = if rng.odd(3) { rng.pick(&["nan", "inf", "-", "1e", "0x1"]).to_string() } else { v.to_string() };
        out.extend_from_slice(format!("{text} ").as_bytes());
        return;
    }
    let bytes: Vec<u8> = match ty {
        "float" => {
            let f = v as f32;
            if little { f.to_le_bytes().to_vec() } else { f.to_be_bytes().to_vec() }
        }
        "double" | "float64" => {
            if little {
                v.to_le_bytes().to_vec()
            } else {
                v.to_be_bytes().to_vec()
            }
        }
        _ => rng.bytes(size_of(ty)),
    };
    out.extend_from_slice(&bytes);
}
