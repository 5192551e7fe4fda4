//! JSON point lists: `[[x, y, z], ...]`, read straight into `[f32; 3]` without an intermediate tree.
//!
//! A point with the wrong number of coordinates is not a syntax error: it is remembered (the first one) and
//! reported as [`Error::WrongShape`] with its index once the document has been read.

use std::fmt;

use serde::Deserialize;
use serde::de::{Deserializer, IgnoredAny, SeqAccess, Visitor};

use crate::error::{Error, Result};
use crate::geometry::Point;

/// Points as read from JSON; call [`Points::into_points`] to get them or the shape error.
#[derive(Debug, Default, Clone)]
pub struct Points {
    points: Vec<Point>,
    /// (index, coordinate count) of the first point that did not have 3 coordinates.
    wrong_shape: Option<(usize, usize)>,
}

impl Points {
    pub fn into_points(self) -> Result<Vec<Point>> {
        match self.wrong_shape {
            Some((index, found)) => Err(Error::WrongShape { index, found }),
            None => Ok(self.points),
        }
    }
}

impl<'de> Deserialize<'de> for Points {
    fn deserialize<D: Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        d.deserialize_seq(PointsVisitor)
    }
}

struct PointsVisitor;

impl<'de> Visitor<'de> for PointsVisitor {
    type Value = Points;

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("a list of [x, y, z] points")
    }

    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> std::result::Result<Points, A::Error> {
        let mut out =
            Points { points: Vec::with_capacity(seq.size_hint().unwrap_or(0).min(1 << 20)), wrong_shape: None };
        while let Some(Coords { xyz, count }) = seq.next_element()? {
            if count != 3 && out.wrong_shape.is_none() {
                out.wrong_shape = Some((out.points.len(), count));
            }
            out.points.push(xyz);
        }
        Ok(out)
    }
}

/// One point: up to three coordinates kept, the total count remembered.
struct Coords {
    xyz: Point,
    count: usize,
}

impl<'de> Deserialize<'de> for Coords {
    fn deserialize<D: Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        struct CoordsVisitor;
        impl<'de> Visitor<'de> for CoordsVisitor {
            type Value = Coords;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("a point [x, y, z] of three numbers")
            }
            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> std::result::Result<Coords, A::Error> {
                let mut xyz = [0.0f32; 3];
                let mut count = 0;
                while count < 3 {
                    match seq.next_element::<f64>()? {
                        // Out-of-range values become ±inf here and are reported as non-finite later.
                        Some(v) => xyz[count] = v as f32,
                        None => return Ok(Coords { xyz, count }),
                    }
                    count += 1;
                }
                while seq.next_element::<IgnoredAny>()?.is_some() {
                    count += 1;
                }
                Ok(Coords { xyz, count })
            }
        }
        d.deserialize_seq(CoordsVisitor)
    }
}

pub fn json_error(e: serde_json::Error) -> Error {
    Error::malformed("JSON", e.to_string())
}

/// Decode a document `{"points": [[x, y, z], ...], ...}` (other fields ignored) or a bare list.
pub fn decode(bytes: &[u8]) -> Result<Vec<Point>> {
    let first = bytes.iter().find(|b| !b.is_ascii_whitespace());
    let points = if first == Some(&b'[') {
        serde_json::from_slice::<Points>(bytes).map_err(json_error)?
    } else {
        #[derive(Deserialize)]
        struct Object {
            points: Points,
        }
        serde_json::from_slice::<Object>(bytes).map_err(json_error)?.points
    };
    points.into_points()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_points() {
        assert_eq!(
            decode(br#"{"points": [[1, 2, 3], [4.5, -1e-3, 0]]}"#).unwrap(),
            vec![[1.0, 2.0, 3.0], [4.5, -1e-3, 0.0]]
        );
        assert_eq!(decode(b"[[1,2,3]]").unwrap(), vec![[1.0, 2.0, 3.0]]);
        assert!(decode(br#"{"points": []}"#).unwrap().is_empty());
    }

    #[test]
    fn wrong_shapes_name_the_point() {
        match decode(br#"{"points": [[1, 2, 3], [1, 2], [1, 2, 3, 4]]}"#) {
            Err(Error::WrongShape { index: 1, found: 2 }) => {}
            other => panic!("{other:?}"),
        }
        match decode(br#"{"points": [[1, 2, 3, 4]]}"#) {
            Err(Error::WrongShape { index: 0, found: 4 }) => {}
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn malformed_documents() {
        for bad in [&b"{"[..], b"{\"points\": 3}", b"{\"points\": [[1, \"a\", 3]]}", b"{}", b"", b"[[1,2,3],]"] {
            assert!(matches!(decode(bad), Err(Error::Malformed { .. })), "{}", String::from_utf8_lossy(bad));
        }
    }

    #[test]
    fn huge_values_become_infinite() {
        let p = decode(b"[[1e300, 0, 0]]").unwrap();
        assert!(p[0][0].is_infinite());
    }
}
