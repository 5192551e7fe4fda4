//! Little-endian f32 `x, y, z` triples with no header.

use crate::error::{Error, Result};
use crate::geometry::Point;

pub fn decode(bytes: &[u8], max_points: usize) -> Result<Vec<Point>> {
    if bytes.len() % 12 != 0 {
        return Err(Error::malformed(
            "raw f32 body",
            format!("{} bytes is not a whole number of x,y,z f32 triples (12 bytes each)", bytes.len()),
        ));
    }
    let count = bytes.len() / 12;
    if count > max_points {
        return Err(Error::TooManyPoints { count, max: max_points });
    }
    Ok(bytes
        .chunks_exact(12)
        .map(|c| [0, 1, 2].map(|k| f32::from_le_bytes([c[4 * k], c[4 * k + 1], c[4 * k + 2], c[4 * k + 3]])))
        .collect())
}

pub fn encode(points: &[Point]) -> Vec<u8> {
    points.iter().flatten().flat_map(|c| c.to_le_bytes()).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_errors() {
        let pts = vec![[1.0, -2.5, 3.0], [0.0, 1e-3, 7.0]];
        assert_eq!(decode(&encode(&pts), 10).unwrap(), pts);
        assert!(matches!(decode(&[0u8; 13], 10), Err(Error::Malformed { .. })));
        assert!(matches!(decode(&[0u8; 36], 2), Err(Error::TooManyPoints { count: 3, max: 2 })));
        assert!(decode(&[], 10).unwrap().is_empty());
    }
}
