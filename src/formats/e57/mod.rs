//! ASTM E57 over the `e57` crate (pure Rust; reads and writes what libE57Format does).
//!
//! Reading: every scan, cartesian or spherical, put into the file's frame by its pose, less one origin
//! ([`origin_near`] of the first point) so that f32 keeps the coordinates' millimetres. A point whose coordinates the file marks as
//! not meaningful (`cartesianInvalidState` / `sphericalInvalidState` other than 0) has no position to predict
//! from and is left out of the cloud the models read. Each scan's sensor is the origin of the scan's own frame:
//! its pose's translation.
//!
//! Writing over an E57 that was read: the same file — every scan with its GUID, pose, metadata, prototype and
//! every value as read, the images, the extensions — with the predictions added to each point:
//! `nor:normalX/Y/Z` (libE57Format's surface-normals extension, which CloudCompare reads), turned into the scan's
//! own frame, and `geoattn:sharp`, `geoattn:sharpProbability`, `geoattn:orientConfidence`. A point left out of the
//! prediction gets a zero normal and probabilities of 0. Fields of those names already in the file are replaced.
//! Writing any other cloud: one scan of cartesian doubles with the same fields.

use std::io::{Cursor, Read, Seek, Write};

use e57::{
    E57Reader, E57Writer, Extension, Image, Projection, Record, RecordDataType, RecordName, RecordValue, Transform,
};

use crate::error::{Error, Result};
use crate::formats::{Annotated, Cloud, FileContext, Format, Sensors, Source, origin_near};
use crate::geometry::Point;

mod rewrite;
mod stream;
mod xml;

pub use rewrite::{Rewrite, rewrite_file};
pub use stream::E57Stream;

const FORMAT: &str = "E57";

/// libE57Format's surface-normals extension.
pub const NORMALS_NAMESPACE: &str = "nor";
pub const NORMALS_URL: &str = "http://www.libe57.org/E57_NOR_surface_normals.txt";
/// geoattn's per-point predictions besides the normals.
pub const GEOATTN_NAMESPACE: &str = "geoattn";
pub const GEOATTN_URL: &str = "https://github.com/geoattn/geoattn/blob/main/docs/formats.md#e57";

fn bad(e: impl std::fmt::Display) -> Error {
    Error::malformed(FORMAT, e.to_string())
}

/// Where a scan's coordinates are in its prototype.
enum Coordinates {
    Cartesian { xyz: [usize; 3], state: Option<usize> },
    Spherical { rae: [usize; 3], state: Option<usize> },
}

impl Coordinates {
    fn of(prototype: &[Record]) -> Option<Self> {
        let at = |name: RecordName| prototype.iter().position(|r| r.name == name);
        let cartesian = [RecordName::CartesianX, RecordName::CartesianY, RecordName::CartesianZ].map(at);
        if let [Some(x), Some(y), Some(z)] = cartesian {
            return Some(Coordinates::Cartesian { xyz: [x, y, z], state: at(RecordName::CartesianInvalidState) });
        }
        let spherical =
            [RecordName::SphericalRange, RecordName::SphericalAzimuth, RecordName::SphericalElevation].map(at);
        if let [Some(r), Some(a), Some(e)] = spherical {
            return Some(Coordinates::Spherical { rae: [r, a, e], state: at(RecordName::SphericalInvalidState) });
        }
        None
    }

    /// Whether the file may mark some of the scan's points as having no coordinates.
    fn marks_invalid(&self) -> bool {
        matches!(self, Coordinates::Cartesian { state: Some(_), .. } | Coordinates::Spherical { state: Some(_), .. })
    }

    /// Scan `s`'s, which it must have.
    fn of_scan(s: usize, pc: &e57::PointCloud) -> Result<Self> {
        Self::of(&pc.prototype).ok_or_else(|| bad(format!("scan {s} has neither cartesian nor spherical coordinates")))
    }

    /// The point in its scan's own frame, or `None` where the file says its coordinates mean nothing.
    fn read(&self, prototype: &[Record], values: &[RecordValue]) -> Result<Option<[f64; 3]>> {
        let value = |i: usize| -> Result<f64> {
            let v = values.get(i).ok_or_else(|| bad("a point has fewer values than its prototype"))?;
            v.to_f64(&prototype[i].data_type).map_err(bad)
        };
        let meaningful =
            |state: Option<usize>| -> Result<bool> { Ok(state.map(value).transpose()?.unwrap_or(0.0) == 0.0) };
        match *self {
            Coordinates::Cartesian { xyz, state } => {
                if !meaningful(state)? {
                    return Ok(None);
                }
                Ok(Some([value(xyz[0])?, value(xyz[1])?, value(xyz[2])?]))
            }
            Coordinates::Spherical { rae, state } => {
                if !meaningful(state)? {
                    return Ok(None);
                }
                let (r, azimuth, elevation) = (value(rae[0])?, value(rae[1])?, value(rae[2])?);
                let flat = r * elevation.cos();
                Ok(Some([flat * azimuth.cos(), flat * azimuth.sin(), r * elevation.sin()]))
            }
        }
    }
}

/// A scan's pose as a rotation matrix and translation: from the scan's frame to the file's.
#[derive(Debug, Clone, Copy)]
struct Pose {
    rotation: [[f64; 3]; 3],
    translation: [f64; 3],
}

impl Pose {
    fn of(transform: Option<&Transform>) -> Self {
        let Some(t) = transform else {
            return Pose { rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], translation: [0.0; 3] };
        };
        let q = &t.rotation;
        // Normalised, so that a quaternion written with few digits still turns without scaling.
        let norm = (q.w * q.w + q.x * q.x + q.y * q.y + q.z * q.z).sqrt();
        let (w, x, y, z) =
            if norm > 0.0 { (q.w / norm, q.x / norm, q.y / norm, q.z / norm) } else { (1.0, 0.0, 0.0, 0.0) };
        let rotation = [
            [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
            [2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)],
            [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)],
        ];
        Pose { rotation, translation: [t.translation.x, t.translation.y, t.translation.z] }
    }

    fn to_file(self, p: [f64; 3]) -> [f64; 3] {
        let r = &self.rotation;
        [0, 1, 2].map(|i| r[i][0] * p[0] + r[i][1] * p[1] + r[i][2] * p[2] + self.translation[i])
    }

    /// A direction in the file's frame, in the scan's.
    fn direction_to_scan(&self, d: Point) -> [f64; 3] {
        let r = &self.rotation;
        let d = d.map(f64::from);
        [0, 1, 2].map(|j| r[0][j] * d[0] + r[1][j] * d[1] + r[2][j] * d[2])
    }
}

fn open(bytes: &[u8]) -> Result<E57Reader<Cursor<&[u8]>>> {
    check_header(bytes, bytes.len() as u64)?;
    E57Reader::new(Cursor::new(bytes)).map_err(bad)
}

/// An E57 on disk opened for reading, its header checked as a request's bytes are.
fn open_file(path: &std::path::Path) -> Result<E57Reader<std::io::BufReader<std::fs::File>>> {
    let io = |e: std::io::Error| Error::InvalidParameter { name: "input", message: format!("{}: {e}", path.display()) };
    let mut file = std::fs::File::open(path).map_err(io)?;
    let length = file.metadata().map_err(io)?.len();
    let mut head = Vec::with_capacity(48);
    (&mut file).take(48).read_to_end(&mut head).map_err(io)?;
    check_header(&head, length)?;
    file.rewind().map_err(io)?;
    E57Reader::new(std::io::BufReader::with_capacity(1 << 20, file)).map_err(bad)
}

/// The file header's XML section against the file's `length` (`head`: its first bytes): the crate allocates the
/// section's declared length (up to its own cap, tens of MiB) before it reads it.
fn check_header(head: &[u8], length: u64) -> Result<()> {
    if head.len() < 48 || &head[..8] != b"ASTM-E57" {
        return Err(bad("not an E57 file: no `ASTM-E57` signature and 48-byte header"));
    }
    let field = |at: usize| u64::from_le_bytes(head[at..at + 8].try_into().expect("eight bytes"));
    let (offset, xml) = (field(24), field(32));
    if offset.checked_add(xml).is_none_or(|end| end > length) {
        return Err(bad(format!(
            "the XML section ({xml} bytes at byte {offset}) runs past the end of the file ({length} bytes)"
        )));
    }
    Ok(())
}

pub fn decode(bytes: Vec<u8>, max_points: usize) -> Result<Cloud> {
    let mut reader = open(&bytes)?;
    let scans = reader.pointclouds();
    let declared = scans.iter().fold(0u64, |sum, pc| sum.saturating_add(pc.records));
    if declared > max_points as u64 {
        return Err(Error::TooManyPoints { count: usize::try_from(declared).unwrap_or(usize::MAX), max: max_points });
    }
    let mut points = Vec::new();
    let mut sensors = Vec::with_capacity(scans.len());
    let mut scan_of_point = Vec::new();
    // The first point's, in the file's frame: a file may keep far coordinates in its points or in its poses.
    let mut origin = None;
    for (s, pc) in scans.iter().enumerate() {
        let coordinates = Coordinates::of_scan(s, pc)?;
        let pose = Pose::of(pc.transform.as_ref());
        sensors.push(pose.translation);
        for values in reader.pointcloud_raw(pc).map_err(bad)? {
            let values = values.map_err(bad)?;
            if let Some(p) = coordinates.read(&pc.prototype, &values)? {
                let p = pose.to_file(p);
                let origin = *origin.get_or_insert_with(|| origin_near(p));
                points.push([0, 1, 2].map(|k| (p[k] - origin[k]) as f32));
                if scans.len() > 1 {
                    scan_of_point.push(s as u32);
                }
            }
        }
    }
    drop(reader);
    let origin = origin.unwrap_or([0.0; 3]);
    let positions: Vec<_> = sensors.iter().map(|p| [0, 1, 2].map(|k| (p[k] - origin[k]) as f32)).collect();
    let sensors = (!positions.is_empty()).then(|| std::sync::Arc::new(Sensors { positions, scan_of_point }));
    let source = std::sync::Arc::new(Source { format: Format::E57, bytes });
    Ok(Cloud { points, file: FileContext { origin, sensors, source: Some(source) } })
}

/// Which predictions a file gets.
#[derive(Debug, Clone, Copy)]
pub(super) struct Fields {
    normals: bool,
    sharp: bool,
    probability: bool,
    confidence: bool,
}

impl Fields {
    pub(super) fn of(cloud: &Annotated<'_>) -> Self {
        Self {
            normals: cloud.normals.is_some(),
            sharp: cloud.sharp.is_some(),
            probability: cloud.sharp_probability.is_some(),
            confidence: cloud.orient_confidence.is_some(),
        }
    }
}

/// One point's predictions, in the file's frame; zero where the cloud has none of a kind.
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct Predicted {
    normal: Point,
    sharp: bool,
    probability: f32,
    confidence: f32,
}

impl Predicted {
    pub(super) fn of(cloud: &Annotated<'_>, i: usize) -> Self {
        Self {
            normal: cloud.normals.map_or([0.0; 3], |n| n[i]),
            sharp: cloud.sharp.is_some_and(|s| s[i]),
            probability: cloud.sharp_probability.map_or(0.0, |s| s[i]),
            confidence: cloud.orient_confidence.map_or(0.0, |s| s[i]),
        }
    }
}

/// The fields the predictions add, and their types.
fn prediction_records(fields: Fields) -> Vec<Record> {
    let unit = RecordDataType::Single { min: Some(-1.0), max: Some(1.0) };
    let share = RecordDataType::Single { min: Some(0.0), max: Some(1.0) };
    let ours = |name: &str| RecordName::Unknown { namespace: GEOATTN_NAMESPACE.into(), name: name.into() };
    let mut records = Vec::new();
    if fields.normals {
        for axis in ["normalX", "normalY", "normalZ"] {
            let name = RecordName::Unknown { namespace: NORMALS_NAMESPACE.into(), name: axis.into() };
            records.push(Record { name, data_type: unit.clone() });
        }
    }
    if fields.sharp {
        records.push(Record { name: ours("sharp"), data_type: RecordDataType::Integer { min: 0, max: 1 } });
    }
    if fields.probability {
        records.push(Record { name: ours("sharpProbability"), data_type: share.clone() });
    }
    if fields.confidence {
        records.push(Record { name: ours("orientConfidence"), data_type: share });
    }
    records
}

/// The state fields with the integer range the standard gives them: files written with a narrower one (0 to 1
/// for a cartesian state that is never 2) hold the same values, and the writer takes the standard's only.
fn standard_range(mut record: Record) -> Record {
    let max = match record.name {
        RecordName::CartesianInvalidState | RecordName::SphericalInvalidState => 2,
        RecordName::IsColorInvalid | RecordName::IsIntensityInvalid | RecordName::IsTimeStampInvalid => 1,
        _ => return record,
    };
    if let RecordDataType::Integer { min, max: declared } = record.data_type
        && min >= 0
        && declared <= max
    {
        record.data_type = RecordDataType::Integer { min: 0, max };
    }
    record
}

fn is_prediction(name: &RecordName) -> bool {
    matches!(name, RecordName::Unknown { namespace, .. } if namespace == NORMALS_NAMESPACE || namespace == GEOATTN_NAMESPACE)
}

/// The predictions' values for point `i` (or a point the models never saw, for `None`), normals in `pose`'s frame.
/// A point's prediction values in its scan's frame; zeros for a point left out of the prediction (`None`).
fn prediction_values(fields: Fields, predicted: Option<Predicted>, pose: &Pose, out: &mut Vec<RecordValue>) {
    let p = predicted.unwrap_or_default();
    if fields.normals {
        let n = if predicted.is_some() { pose.direction_to_scan(p.normal) } else { [0.0; 3] };
        out.extend(n.map(|c| RecordValue::Single(c.clamp(-1.0, 1.0) as f32)));
    }
    if fields.sharp {
        out.push(RecordValue::Integer(p.sharp as i64));
    }
    if fields.probability {
        out.push(RecordValue::Single(p.probability.clamp(0.0, 1.0)));
    }
    if fields.confidence {
        out.push(RecordValue::Single(p.confidence.clamp(0.0, 1.0)));
    }
}

pub fn encode(cloud: &Annotated<'_>) -> Result<Vec<u8>> {
    let mut out = Cursor::new(Vec::new());
    match cloud.source_of(&[Format::E57]) {
        Some(source) => {
            let mut i = 0;
            let mut next = || {
                i += 1;
                Ok(Predicted::of(cloud, i - 1))
            };
            rewrite::rewrite(open(&source.bytes)?, Fields::of(cloud), cloud.points.len(), &mut next, &mut out)?
        }
        None => encode_new(cloud, &mut out)?,
    }
    Ok(out.into_inner())
}

fn written(e: e57::Error) -> Error {
    Error::Internal(format!("writing E57: {e}"))
}

/// A scan the file holds but the `e57` crate will not write back (a prototype it refuses: one of the return
/// fields without the other, say): the file is fine, its answer has to come in another format.
fn unwritable(scan: usize, e: e57::Error) -> Error {
    Error::InvalidParameter {
        name: "output",
        message: format!(
            "scan {scan} of this E57 cannot be written back as E57 ({e}); ask for the answer as PLY, LAS or PCD"
        ),
    }
}

fn register_ours<T: Read + Write + Seek>(writer: &mut E57Writer<T>) -> Result<()> {
    writer.register_extension(Extension::new(NORMALS_NAMESPACE, NORMALS_URL)).map_err(written)?;
    writer.register_extension(Extension::new(GEOATTN_NAMESPACE, GEOATTN_URL)).map_err(written)
}

fn encode_new<T: Read + Write + Seek>(cloud: &Annotated<'_>, out: T) -> Result<()> {
    let mut writer = E57Writer::new(out, &new_guid("file")).map_err(written)?;
    register_ours(&mut writer)?;
    let double = || RecordDataType::Double { min: None, max: None };
    let mut prototype: Vec<Record> = [RecordName::CartesianX, RecordName::CartesianY, RecordName::CartesianZ]
        .map(|name| Record { name, data_type: double() })
        .into();
    let fields = Fields::of(cloud);
    prototype.extend(prediction_records(fields));
    let identity = Pose::of(None);
    let mut scan = writer.add_pointcloud(&new_guid("scan"), prototype).map_err(written)?;
    for i in 0..cloud.points.len() {
        let mut values: Vec<RecordValue> = cloud.position(i).map(RecordValue::Double).into();
        prediction_values(fields, Some(Predicted::of(cloud, i)), &identity, &mut values);
        scan.add_point(values).map_err(written)?;
    }
    scan.finalize().map_err(written)?;
    writer.finalize().map_err(written)
}

/// One image and its blobs, as read.
fn copy_image<R: Read + Seek, W: Read + Write + Seek>(
    reader: &mut E57Reader<R>,
    writer: &mut E57Writer<W>,
    image: &Image,
) -> Result<()> {
    // A representation's image and mask as read, for the writer's `add_*` to take as readers.
    let mut blobs = |image: &e57::Blob, mask: Option<&e57::Blob>| -> Result<(Vec<u8>, Option<Vec<u8>>)> {
        let mut read = |b: &e57::Blob| -> Result<Vec<u8>> {
            let mut data = Vec::new();
            reader.blob(b, &mut data).map_err(bad)?;
            Ok(data)
        };
        Ok((read(image)?, mask.map(&mut read).transpose()?))
    };
    let guid = image.guid.clone().unwrap_or_else(|| new_guid("image"));
    let mut w = writer.add_image(&guid).map_err(written)?;
    if let Some(v) = &image.name {
        w.set_name(v);
    }
    if let Some(v) = &image.description {
        w.set_description(v);
    }
    if let Some(v) = &image.pointcloud_guid {
        w.set_pointcloud_guid(v);
    }
    if let Some(v) = &image.transform {
        w.set_transform(v.clone());
    }
    if let Some(v) = &image.acquisition {
        w.set_acquisition(v.clone());
    }
    if let Some(v) = &image.sensor_vendor {
        w.set_sensor_vendor(v);
    }
    if let Some(v) = &image.sensor_model {
        w.set_sensor_model(v);
    }
    if let Some(v) = &image.sensor_serial {
        w.set_sensor_serial(v);
    }
    if let Some(v) = &image.visual_reference {
        let (data, mask) = blobs(&v.blob.data, v.mask.as_ref())?;
        let format = v.blob.format.clone();
        with_mask(&mask, |m| w.add_visual_reference(format, &mut &data[..], v.properties.clone(), m))
            .map_err(written)?;
    }
    match &image.projection {
        Some(Projection::Pinhole(p)) => {
            let (data, mask) = blobs(&p.blob.data, p.mask.as_ref())?;
            let format = p.blob.format.clone();
            with_mask(&mask, |m| w.add_pinhole(format, &mut &data[..], p.properties.clone(), m))
        }
        Some(Projection::Spherical(p)) => {
            let (data, mask) = blobs(&p.blob.data, p.mask.as_ref())?;
            let format = p.blob.format.clone();
            with_mask(&mask, |m| w.add_spherical(format, &mut &data[..], p.properties.clone(), m))
        }
        Some(Projection::Cylindrical(p)) => {
            let (data, mask) = blobs(&p.blob.data, p.mask.as_ref())?;
            let format = p.blob.format.clone();
            with_mask(&mask, |m| w.add_cylindrical(format, &mut &data[..], p.properties.clone(), m))
        }
        None => Ok(()),
    }
    .map_err(written)?;
    w.finalize().map_err(written)
}

fn with_mask<T>(mask: &Option<Vec<u8>>, f: impl FnOnce(Option<&mut dyn Read>) -> T) -> T {
    let mut mask = mask.as_deref();
    f(mask.as_mut().map(|m| m as &mut dyn Read))
}

/// A GUID for something geoattn writes that had none: unique per process and call.
fn new_guid(what: &str) -> String {
    use std::sync::atomic::{AtomicU64, Ordering};
    static COUNT: AtomicU64 = AtomicU64::new(0);
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos());
    format!("{{geoattn-{what}-{nanos:x}-{:x}-{}}}", std::process::id(), COUNT.fetch_add(1, Ordering::Relaxed))
}
