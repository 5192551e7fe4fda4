//! Text clouds, one point per line: `x y z` (PCPNet `.xyz`), separated by spaces, tabs or commas. Extra
//! columns are ignored; blank lines and `#` comments are skipped.

use std::fmt::Write as _;

use crate::error::{Error, Result};
use crate::formats::Annotated;
use crate::geometry::Point;

pub fn decode(bytes: &[u8], max_points: usize) -> Result<Vec<Point>> {
    let text = std::str::from_utf8(bytes).map_err(|e| Error::malformed("xyz text", format!("not UTF-8: {e}")))?;
    let mut points = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        if points.len() == max_points {
            let count = points.len() + 1 + text.lines().skip(n + 1).filter(|l| !l.trim().is_empty()).count();
            return Err(Error::TooManyPoints { count, max: max_points });
        }
        let mut fields = line.split(|c: char| c.is_whitespace() || c == ',').filter(|f| !f.is_empty());
        let mut p = [0.0f32; 3];
        for (k, c) in p.iter_mut().enumerate() {
            let field = fields.next().ok_or_else(|| {
                Error::malformed("xyz text", format!("line {} has {k} values, expected at least 3", n + 1))
            })?;
            *c = field
                .parse()
                .map_err(|_| Error::malformed("xyz text", format!("line {}: `{field}` is not a number", n + 1)))?;
        }
        points.push(p);
    }
    Ok(points)
}

/// `x y z nx ny nz sharp_probability` per line; missing outputs are written as 0.
pub fn encode(cloud: &Annotated<'_>) -> Vec<u8> {
    let mut out = String::with_capacity(cloud.points.len() * 64);
    for i in 0..cloud.points.len() {
        let p = cloud.position(i);
        let n = cloud.normals.map_or([0.0; 3], |n| n[i]);
        let s = cloud.sharp_probability.map_or(0.0, |s| s[i]);
        let _ = writeln!(out, "{} {} {} {} {} {} {}", p[0], p[1], p[2], n[0], n[1], n[2], s);
    }
    out.into_bytes()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_pcpnet_lines() {
        let text = b"# comment\n1 2 3\n\n  -0.5\t0.25 1e-3 9 9\n4,5,6\n";
        assert_eq!(decode(text, 10).unwrap(), vec![[1.0, 2.0, 3.0], [-0.5, 0.25, 1e-3], [4.0, 5.0, 6.0]]);
    }

    #[test]
    fn errors_name_the_line() {
        let e = decode(b"1 2 3\n1 2\n", 10).unwrap_err().to_string();
        assert!(e.contains("line 2"), "{e}");
        let e = decode(b"1 x 3\n", 10).unwrap_err().to_string();
        assert!(e.contains("`x`"), "{e}");
        assert!(matches!(decode(b"1 2 3\n4 5 6\n7 8 9\n", 2), Err(Error::TooManyPoints { count: 3, max: 2 })));
        assert!(decode(&[0xff, 0xfe], 2).is_err());
    }

    #[test]
    fn writes_seven_columns() {
        let pts = [[1.0, 2.0, 3.0]];
        let normals = [[0.0, 0.0, 1.0]];
        let prob = [0.25];
        let text = encode(&Annotated {
            points: &pts,
            normals: Some(&normals),
            sharp: None,
            sharp_probability: Some(&prob),
            orient_confidence: None,
            file: &crate::formats::FileContext::PLAIN,
        });
        assert_eq!(String::from_utf8(text).unwrap(), "1 2 3 0 0 1 0.25\n");
    }
}
