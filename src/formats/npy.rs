//! NumPy `.npy`: read float32/float64 `[M, 3]` (C or Fortran order; extra columns after x, y, z are
//! ignored, so this server's own `[M, 7]` output reads back); write float32 `[M, 7]`
//! (`x y z nx ny nz sharp_probability`).

use npyz::WriterBuilder;

use crate::error::{Error, Result};
use crate::formats::Annotated;
use crate::geometry::Point;

const FORMAT: &str = "npy";

pub fn decode(bytes: &[u8], max_points: usize) -> Result<Vec<Point>> {
    let file = npyz::NpyFile::new(bytes).map_err(|e| Error::malformed(FORMAT, e.to_string()))?;
    let shape = file.shape().to_vec();
    if shape.len() != 2 || !(3..=64).contains(&shape[1]) {
        return Err(Error::malformed(FORMAT, format!("expected shape [M, 3], found {shape:?}")));
    }
    let cols = shape[1] as usize;
    let m = usize::try_from(shape[0]).map_err(|_| Error::malformed(FORMAT, "too many rows"))?;
    if m > max_points {
        return Err(Error::TooManyPoints { count: m, max: max_points });
    }
    let fortran = file.order() == npyz::Order::Fortran;
    let values: Vec<f32> = match file.try_data::<f32>() {
        Ok(data) => read_all(data, m * cols)?,
        Err(file) => match file.try_data::<f64>() {
            Ok(data) => read_all(data, m * cols)?.into_iter().map(|v: f64| v as f32).collect(),
            Err(file) => {
                return Err(Error::malformed(FORMAT, format!("dtype {} is not float32 or float64", file.dtype().descr())));
            }
        },
    };
    Ok((0..m)
        .map(|i| if fortran { [values[i], values[m + i], values[2 * m + i]] } else { [values[cols * i], values[cols * i + 1], values[cols * i + 2]] })
        .collect())
}

fn read_all<T: npyz::Deserialize, R: std::io::Read>(data: npyz::NpyReader<T, R>, n: usize) -> Result<Vec<T>> {
    // Capacity from the header only up to a bound: a lying header must not allocate gigabytes.
    let mut out = Vec::with_capacity(n.min(1 << 22));
    for v in data {
        out.push(v.map_err(|e| Error::malformed(FORMAT, format!("truncated data: {e}")))?);
    }
    if out.len() != n {
        return Err(Error::malformed(FORMAT, format!("expected {n} values, found {}", out.len())));
    }
    Ok(out)
}

pub fn encode(cloud: &Annotated<'_>) -> Vec<u8> {
    let m = cloud.points.len();
    let mut out = Vec::with_capacity(128 + m * 28);
    let mut writer = npyz::WriteOptions::<f32>::new()
        .default_dtype()
        .shape(&[m as u64, 7])
        .writer(&mut out)
        .begin_nd()
        .expect("writing to memory cannot fail");
    for i in 0..m {
        let p = cloud.points[i];
        let n = cloud.normals.map_or([0.0; 3], |n| n[i]);
        let s = cloud.sharp_probability.map_or(0.0, |s| s[i]);
        writer.extend([p[0], p[1], p[2], n[0], n[1], n[2], s]).expect("writing to memory cannot fail");
    }
    writer.finish().expect("writing to memory cannot fail");
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn npy(descr: &str, fortran: bool, shape: &str, data: &[u8]) -> Vec<u8> {
        let mut header = format!("{{'descr': '{descr}', 'fortran_order': {}, 'shape': {shape}, }}", if fortran { "True" } else { "False" });
        while (10 + header.len() + 1) % 64 != 0 {
            header.push(' ');
        }
        header.push('\n');
        let mut b = b"\x93NUMPY\x01\x00".to_vec();
        b.extend((header.len() as u16).to_le_bytes());
        b.extend(header.as_bytes());
        b.extend(data);
        b
    }

    #[test]
    fn float32_and_float64_c_and_fortran() {
        let f32s: Vec<u8> = [1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0].iter().flat_map(|v| v.to_le_bytes()).collect();
        let f64s: Vec<u8> = [1.0f64, 2.0, 3.0, 4.0, 5.0, 6.0].iter().flat_map(|v| v.to_le_bytes()).collect();
        let want = vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]];
        assert_eq!(decode(&npy("<f4", false, "(2, 3)", &f32s), 10).unwrap(), want);
        assert_eq!(decode(&npy("<f8", false, "(2, 3)", &f64s), 10).unwrap(), want);
        assert_eq!(decode(&npy("<f4", true, "(2, 3)", &f32s), 10).unwrap(), vec![[1.0, 3.0, 5.0], [2.0, 4.0, 6.0]]);
        let wide: Vec<u8> = [1.0f32, 2.0, 3.0, 9.0, 4.0, 5.0, 6.0, 9.0].iter().flat_map(|v| v.to_le_bytes()).collect();
        assert_eq!(decode(&npy("<f4", false, "(2, 4)", &wide), 10).unwrap(), want);
    }

    #[test]
    fn malformed() {
        let f32s: Vec<u8> = [1.0f32; 6].iter().flat_map(|v| v.to_le_bytes()).collect();
        assert!(matches!(decode(&npy("<f4", false, "(3, 2)", &f32s), 10), Err(Error::Malformed { .. })));
        assert!(matches!(decode(&npy("<f4", false, "(6,)", &f32s), 10), Err(Error::Malformed { .. })));
        assert!(matches!(decode(&npy("<i4", false, "(2, 3)", &f32s), 10), Err(Error::Malformed { .. })));
        assert!(matches!(decode(&npy("<f4", false, "(4, 3)", &f32s), 10), Err(Error::Malformed { .. })));
        assert!(matches!(decode(&npy("<f4", false, "(2, 3)", &f32s), 1), Err(Error::TooManyPoints { .. })));
        assert!(matches!(decode(b"not numpy", 10), Err(Error::Malformed { .. })));
        let good = npy("<f4", false, "(2, 3)", &f32s);
        for cut in 0..good.len() {
            let _ = decode(&good[..cut], 10);
        }
    }

    #[test]
    fn writes_m_by_7() {
        let pts = [[1.0, 2.0, 3.0]];
        let bytes = encode(&Annotated { points: &pts, normals: None, sharp: None, sharp_probability: None });
        let file = npyz::NpyFile::new(&bytes[..]).unwrap();
        assert_eq!(file.shape(), &[1, 7]);
        assert_eq!(file.into_vec::<f32>().unwrap(), vec![1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 0.0]);
    }
}
