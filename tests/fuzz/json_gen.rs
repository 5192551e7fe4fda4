//! JSON documents for the `/v1` body and the bare point lists: mostly the right structure with the wrong
//! details (points of 2 or 4 coordinates, strings for numbers, numbers past f32, nesting past serde_json's
//! limit), written as text so that malformed syntax can be spliced in.

use super::rng::{EDGE_COUNTS, Rng};

/// A number as JSON text, from plain to absurd.
pub fn number(rng: &mut Rng) -> String {
    match if rng.calm { 9 + rng.below(291) } else { rng.below(300) } {
        0..=4 => rng.pick(EDGE_COUNTS).to_string(),
        5 => rng
            .pick(&["1e400", "-1e400", "1e-400", "-0", "0.0000000000000000000001", "123456789012345678901234567890"])
            .to_string(),
        6..=8 => format!("-{}", rng.pick(EDGE_COUNTS)),
        // Short numbers: the most values per byte a client can send.
        9..=99 => rng.pick(&["0", "1", "2", "-1"]).to_string(),
        _ => {
            let v = rng.float();
            if v.is_finite() { v.to_string() } else { "1e999".into() }
        }
    }
}

/// Any JSON value, up to `depth` levels deep.
pub fn value(rng: &mut Rng, depth: usize) -> String {
    match if depth == 0 { rng.below(4) } else { rng.below(7) } {
        0 => number(rng),
        1 => rng.pick(&["null", "true", "false"]).to_string(),
        2 => string(rng),
        3 => "[]".into(),
        4 | 5 => {
            let items: Vec<String> = (0..rng.below(5)).map(|_| value(rng, depth - 1)).collect();
            format!("[{}]", items.join(","))
        }
        _ => {
            let items: Vec<String> =
                (0..rng.below(4)).map(|_| format!("{}:{}", string(rng), value(rng, depth - 1))).collect();
            format!("{{{}}}", items.join(","))
        }
    }
}

pub fn string(rng: &mut Rng) -> String {
    rng.pick(&[
        "\"\"",
        "\"points\"",
        "\"x\"",
        "\"\\u0000\"",
        "\"\\ud800\"",
        "\"normals\"",
        "\"sharp\"",
        "\"ga\"",
        "\"pca\"",
        "\"consistent\"",
        "\"viewpoint:1,2,3\"",
        "\"\\\"\"",
    ])
    .to_string()
}

/// Points: a list of mostly three-number lists.
pub fn points(rng: &mut Rng) -> String {
    let n = if rng.chance(90) { rng.below(30) } else { 200 + rng.below(5000) };
    let items: Vec<String> = (0..n)
        .map(|_| {
            if !rng.odd(2) {
                let k = if rng.odd(2) { rng.below(6) } else { 3 };
                let coords: Vec<String> = (0..k).map(|_| number(rng)).collect();
                format!("[{}]", coords.join(", "))
            } else {
                value(rng, 3)
            }
        })
        .collect();
    format!("[{}]", items.join(","))
}

/// Arrays nested deeper than serde_json's recursion limit lets through.
pub fn deep(rng: &mut Rng) -> String {
    let depth = 100 + rng.below(20_000);
    format!("{}{}{}", "[".repeat(depth), number(rng), "]".repeat(if rng.chance(50) { depth } else { rng.below(depth) }))
}

/// The bare list or `{"points": ...}` that `formats::json::decode` reads.
pub fn cloud(rng: &mut Rng) -> Vec<u8> {
    let text = match rng.below(20) {
        0 => deep(rng),
        1..=4 => points(rng),
        _ => format!("{{\"points\": {}{}}}", points(rng), if rng.chance(20) { ", \"extra\": 1" } else { "" }),
    };
    text.into_bytes()
}

/// A `/v1/predict` JSON body: points plus model, outputs and orient, any of them wrong.
pub fn predict_body(rng: &mut Rng) -> Vec<u8> {
    let mut fields = vec![format!("\"points\": {}", if rng.chance(2) { deep(rng) } else { points(rng) })];
    if rng.chance(50) {
        fields.push(format!("\"model\": {}", if rng.chance(95) { string(rng) } else { value(rng, 2) }));
    }
    if rng.chance(50) {
        let list: Vec<String> = (0..rng.below(3))
            .map(|_| if rng.chance(95) { rng.pick(&["\"normals\"", "\"sharp\""]).to_string() } else { string(rng) })
            .collect();
        fields.push(format!("\"outputs\": [{}]", list.join(",")));
    }
    if rng.chance(50) {
        let orient = match rng.below(13) {
            // Long: every form of the field must be read without copying it first.
            12 => format!("{{\"viewpoint\": [{}]}}", vec!["0"; rng.below(50_000)].join(",")),
            0..=5 => rng.pick(&["\"none\"", "\"consistent\""]).to_string(),
            6..=9 => format!("{{\"viewpoint\": [{}, {}, {}]}}", number(rng), number(rng), number(rng)),
            10 => format!("{{\"viewpoint\": {}}}", value(rng, 2)),
            _ => value(rng, 3),
        };
        fields.push(format!("\"orient\": {orient}"));
    }
    if rng.chance(2) {
        fields.push("\"unknown\": 1".into());
    }
    for i in (1..fields.len()).rev() {
        fields.swap(i, rng.below(i + 1));
    }
    format!("{{{}}}", fields.join(", ")).into_bytes()
}
