//! An E57 that was read, written again with the predictions added (see the module's doc): every scan, image and
//! extension as read, each point's values with the predictions after them. The whole-file writer gives it the
//! cloud's predictions by index; a run out of core sends them a block at a time, in the file's order, to a thread
//! that writes the file as it reads the source ([`Rewrite`]).

use std::fs::File;
use std::io::{Read, Seek, Write};
use std::path::Path;
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};
use std::thread::JoinHandle;

use e57::{E57Reader, E57Writer, Record, RecordValue};

use super::{
    Coordinates, Fields, GEOATTN_NAMESPACE, NORMALS_NAMESPACE, Pose, Predicted, bad, copy_image, is_prediction,
    new_guid, open_file, prediction_records, prediction_values, register_ours, standard_range, unwritable, written,
    xml,
};
use crate::error::{Error, Result};
use crate::formats::Annotated;

/// Writes the E57 `reader` reads again into `out`, adding `fields` to every point: the predictions of the
/// `points` points the file holds (its valid ones, in order) from `next_prediction`.
pub(super) fn rewrite<R: Read + Seek, T: Read + Write + Seek>(
    mut reader: E57Reader<R>,
    fields: Fields,
    points: usize,
    next_prediction: &mut dyn FnMut() -> Result<Predicted>,
    out: T,
) -> Result<()> {
    let mut writer = E57Writer::new(out, reader.guid()).map_err(written)?;
    writer.set_coordinate_metadata(reader.coordinate_metadata().map(str::to_owned));
    writer.set_creation(reader.creation());
    for extension in reader.extensions() {
        if extension.namespace != NORMALS_NAMESPACE && extension.namespace != GEOATTN_NAMESPACE {
            writer.register_extension(extension).map_err(written)?;
        }
    }
    register_ours(&mut writer)?;
    let added = prediction_records(fields);
    let mut next = 0usize;
    for (s, pc) in reader.pointclouds().iter().enumerate() {
        let coordinates = Coordinates::of_scan(s, pc)?;
        let pose = Pose::of(pc.transform.as_ref());
        let kept: Vec<usize> = (0..pc.prototype.len()).filter(|&i| !is_prediction(&pc.prototype[i].name)).collect();
        let mut prototype: Vec<Record> = kept.iter().map(|&i| standard_range(pc.prototype[i].clone())).collect();
        prototype.extend(added.iter().cloned());
        let guid = pc.guid.clone().unwrap_or_else(|| new_guid("scan"));
        let mut scan = writer.add_pointcloud(&guid, prototype).map_err(|e| unwritable(s, e))?;
        scan.set_name(pc.name.clone());
        scan.set_description(pc.description.clone());
        scan.set_original_guids(pc.original_guids.clone());
        scan.set_transform(pc.transform.clone());
        scan.set_acquisition_start(pc.acquisition_start.clone());
        scan.set_acquisition_end(pc.acquisition_end.clone());
        scan.set_sensor_vendor(pc.sensor_vendor.clone());
        scan.set_sensor_model(pc.sensor_model.clone());
        scan.set_sensor_serial(pc.sensor_serial.clone());
        scan.set_sensor_sw_version(pc.sensor_sw_version.clone());
        scan.set_sensor_hw_version(pc.sensor_hw_version.clone());
        scan.set_sensor_fw_version(pc.sensor_fw_version.clone());
        scan.set_temperature(pc.temperature);
        scan.set_humidity(pc.humidity);
        scan.set_atmospheric_pressure(pc.atmospheric_pressure);
        scan.set_intensity_limits(pc.intensity_limits.clone());
        scan.set_color_limits(pc.color_limits.clone());
        for values in reader.pointcloud_raw(pc).map_err(bad)? {
            let values = values.map_err(bad)?;
            let seen = coordinates.read(&pc.prototype, &values)?.is_some();
            let predicted = if seen {
                if next == points {
                    return Err(Error::Internal("the E57 file holds more points than were predicted".into()));
                }
                next += 1;
                Some(next_prediction()?)
            } else {
                None
            };
            let mut row: Vec<RecordValue> = kept.iter().map(|&i| values[i].clone()).collect();
            prediction_values(fields, predicted, &pose, &mut row);
            scan.add_point(row).map_err(written)?;
        }
        // As read: the writer would derive them from cartesian points only.
        if pc.cartesian_bounds.is_some() {
            scan.set_cartesian_bounds(pc.cartesian_bounds.clone());
        }
        if pc.spherical_bounds.is_some() {
            scan.set_spherical_bounds(pc.spherical_bounds.clone());
        }
        if pc.index_bounds.is_some() {
            scan.set_index_bounds(pc.index_bounds.clone());
        }
        scan.finalize().map_err(written)?;
    }
    if next != points {
        return Err(Error::Internal("the E57 file holds fewer points than were predicted".into()));
    }
    for image in reader.images() {
        copy_image(&mut reader, &mut writer, &image)?;
    }
    // The crate (0.11) writes a cylindrical image's radius under a misspelt tag that neither it nor libE57Format
    // reads back.
    let original = reader.xml().to_owned();
    writer
        .finalize_customized_xml(|xml| {
            let xml = xml.replace("<readius ", "<radius ").replace("</readius>", "</radius>");
            Ok(xml::restore_dropped(&original, xml))
        })
        .map_err(written)
}

/// Blocks of predictions in flight between a run and its writer thread: enough to keep both busy.
const BLOCKS_IN_FLIGHT: usize = 2;

/// An E57 being written again by a thread of its own, from predictions sent a block at a time.
pub struct Rewrite {
    blocks: Option<SyncSender<Vec<Predicted>>>,
    writer: Option<JoinHandle<Result<()>>>,
}

/// The rewrite of the E57 at `input` (checked as a request's bytes are) into `output`, adding the predictions
/// `shape` has, for the `points` points the file holds.
pub fn rewrite_file(input: &Path, shape: &Annotated<'_>, points: usize, output: File) -> Result<Rewrite> {
    let reader = open_file(input)?;
    let fields = Fields::of(shape);
    let (blocks, received) = sync_channel(BLOCKS_IN_FLIGHT);
    let writer = std::thread::Builder::new()
        .name("e57-writer".into())
        .spawn(move || {
            let mut next = predictions_from(received);
            rewrite(reader, fields, points, &mut next, output)
        })
        .map_err(|e| Error::Internal(format!("starting the E57 writer: {e}")))?;
    Ok(Rewrite { blocks: Some(blocks), writer: Some(writer) })
}

/// The predictions of the blocks `received` sends, one point at a time.
fn predictions_from(received: Receiver<Vec<Predicted>>) -> impl FnMut() -> Result<Predicted> {
    let mut block = Vec::new().into_iter();
    move || loop {
        if let Some(p) = block.next() {
            return Ok(p);
        }
        block = received
            .recv()
            .map_err(|_| Error::Internal("the E57 file holds more points than were predicted".into()))?
            .into_iter();
    }
}

impl Rewrite {
    /// The next `block.points.len()` points' predictions.
    pub fn write(&mut self, block: &Annotated<'_>) -> Result<()> {
        let predicted = (0..block.points.len()).map(|i| Predicted::of(block, i)).collect();
        let sent = self.blocks.as_ref().is_some_and(|blocks| blocks.send(predicted).is_ok());
        if sent {
            return Ok(());
        }
        // The writer stopped: its own error says why.
        self.join()
    }

    /// The file written out, every point's predictions sent.
    pub fn finish(mut self) -> Result<()> {
        self.join()
    }

    fn join(&mut self) -> Result<()> {
        self.blocks = None;
        match self.writer.take().map(JoinHandle::join) {
            Some(Ok(done)) => done,
            Some(Err(_)) => Err(Error::Internal("the E57 writer panicked".into())),
            None => Err(Error::Internal("the E57 writer has stopped".into())),
        }
    }
}
