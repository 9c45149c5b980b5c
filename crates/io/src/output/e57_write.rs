//! E57 to E57: the same scans in the same order, each with its name, GUID, pose, limits,
//! sensor and acquisition fields and every field of its records (read raw, written as
//! read). Remove mode drops the removed points; classify mode keeps them with their
//! invalid state set to 2 (no point), adding the state field where a scan has none.
//! Records that were invalid in the input are written as they were.

use super::{Job, Mode, Setting, Written};
use crate::e57::{E57Input, Record};
use crate::staged::Staged;
use e57::RecordValue;
use e57::{E57Reader, E57Writer, PointCloud, Record as Field, RecordDataType, RecordName};
use pointsieve_core::{Error, Result};

/// Where a scan's invalid-state fields are in the written prototype.
struct States {
    /// Index of cartesianInvalidState, if the scan has cartesian coordinates.
    cartesian: Option<usize>,
    /// Index of sphericalInvalidState, if the scan has spherical coordinates.
    spherical: Option<usize>,
    /// Fields appended to each record (the states the scan lacked).
    appended: usize,
}

/// The prototype written for a scan: its own, in classify mode with an invalid-state
/// field for each kind of coordinates it has, able to hold 2.
fn prototype(pc: &PointCloud, mode: Mode) -> (Vec<Field>, States) {
    let mut proto = pc.prototype.clone();
    let mut st = States {
        cartesian: None,
        spherical: None,
        appended: 0,
    };
    if mode != Mode::Classify {
        return (proto, st);
    }
    let mut slot = |name: RecordName, present: bool, st: &mut States| -> Option<usize> {
        if !present {
            return None;
        }
        let state = Field {
            name: name.clone(),
            data_type: RecordDataType::Integer { min: 0, max: 2 },
        };
        match proto.iter().position(|r| r.name == name) {
            Some(i) => {
                proto[i] = state;
                Some(i)
            }
            None => {
                proto.push(state);
                st.appended += 1;
                Some(proto.len() - 1)
            }
        }
    };
    st.cartesian = slot(
        RecordName::CartesianInvalidState,
        pc.has_cartesian(),
        &mut st,
    );
    st.spherical = slot(
        RecordName::SphericalInvalidState,
        pc.has_spherical(),
        &mut st,
    );
    (proto, st)
}

fn e57_err(job: &Job, e: e57::Error) -> Error {
    Error::io(job.out, std::io::Error::other(e.to_string()))
}

/// E57 to E57 in remove or classify mode (the plan refuses the others).
pub(super) fn e57_to_e57(job: &Job, inp: &E57Input) -> Result<Written> {
    let Job {
        base,
        out,
        mode,
        d,
        cx,
        ..
    } = *job;
    if !matches!(mode, Mode::Remove | Mode::Classify) {
        return Err(Error::Config(format!(
            "{} {}: E57 output takes remove or classify",
            (cx.spell)(Setting::Mode),
            mode.name()
        )));
    }
    crate::las::check_output(out)?;
    let (staged, file) = Staged::create(out, cx.temps)?;
    let sync = file.try_clone().map_err(|e| Error::io(out, e))?;
    let bad = |m: String| Error::bad(&inp.path, m);
    let mut raw = E57Reader::from_file(&inp.path).map_err(|e| bad(e.to_string()))?;
    let mut simple = E57Reader::from_file(&inp.path).map_err(|e| bad(e.to_string()))?;
    let clouds = raw.pointclouds();
    let guid = format!("{}-pointsieve", raw.guid());
    let mut w = E57Writer::new(file, &guid).map_err(|e| e57_err(job, e))?;
    w.set_coordinate_metadata(inp.coordinate_metadata.clone());
    w.set_creation(raw.creation());
    let mut g = base;
    let mut written = 0u64;
    for (i, pc) in clouds.iter().enumerate() {
        let (proto, st) = prototype(pc, mode);
        let guid = pc
            .guid
            .clone()
            .unwrap_or_else(|| format!("{guid}-scan-{i}"));
        let mut pw = w
            .add_pointcloud(&guid, proto)
            .map_err(|e| e57_err(job, e))?;
        copy_metadata(pc, &mut pw);
        let mut points = crate::e57::reader_for(&mut simple, pc).map_err(|e| bad(e.to_string()))?;
        let values = raw.pointcloud_raw(pc).map_err(|e| bad(e.to_string()))?;
        for (n, v) in values.enumerate() {
            if n % 4096 == 0 {
                cx.cancel.check()?;
            }
            let mut v = v.map_err(|e| bad(e.to_string()))?;
            let p = points
                .next()
                .ok_or_else(|| bad("fewer points than raw records".into()))?
                .map_err(|e| bad(e.to_string()))?;
            let valid = Record::world(&p).is_some();
            v.extend(std::iter::repeat_n(RecordValue::Integer(0), st.appended));
            if valid {
                let removed = d.removed(g);
                g += 1;
                if removed && mode == Mode::Remove {
                    continue;
                }
                if removed {
                    for at in [st.cartesian, st.spherical].into_iter().flatten() {
                        v[at] = RecordValue::Integer(2);
                    }
                }
                cx.progress.inc(1);
            }
            pw.add_point(v).map_err(|e| e57_err(job, e))?;
            written += 1;
        }
        pw.finalize().map_err(|e| e57_err(job, e))?;
    }
    if g - base != inp.count as usize {
        return Err(bad(format!(
            "{} valid points read, {} when opened: the file changed",
            g - base,
            inp.count
        )));
    }
    w.finalize().map_err(|e| e57_err(job, e))?;
    sync.sync_all().map_err(|e| Error::io(out, e))?;
    Ok(Written {
        staged,
        points: written,
        notes: vec![format!(
            "{}: E57 written with the input's {} scan(s), poses and fields{}",
            out.display(),
            clouds.len(),
            if mode == Mode::Classify {
                "; removed points flagged invalid (state 2)"
            } else {
                ""
            }
        )],
    })
}

/// The scan's descriptive fields, carried over (bounds are recomputed by the writer).
fn copy_metadata<T: std::io::Read + std::io::Write + std::io::Seek>(
    pc: &PointCloud,
    w: &mut e57::PointCloudWriter<'_, T>,
) {
    w.set_name(pc.name.clone());
    w.set_description(pc.description.clone());
    w.set_original_guids(pc.original_guids.clone());
    w.set_transform(pc.transform.clone());
    w.set_acquisition_start(pc.acquisition_start.clone());
    w.set_acquisition_end(pc.acquisition_end.clone());
    w.set_sensor_vendor(pc.sensor_vendor.clone());
    w.set_sensor_model(pc.sensor_model.clone());
    w.set_sensor_serial(pc.sensor_serial.clone());
    w.set_sensor_sw_version(pc.sensor_sw_version.clone());
    w.set_sensor_hw_version(pc.sensor_hw_version.clone());
    w.set_sensor_fw_version(pc.sensor_fw_version.clone());
    w.set_temperature(pc.temperature);
    w.set_humidity(pc.humidity);
    w.set_atmospheric_pressure(pc.atmospheric_pressure);
    w.set_intensity_limits(pc.intensity_limits.clone());
    w.set_color_limits(pc.color_limits.clone());
}
