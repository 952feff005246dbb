//! Writing the log: frames in order, merged with the bus samples by time, then the
//! `a2d2` metadata record that says where everything came from.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::mpsc::{Receiver, sync_channel};

use super::bus::{BusEvent, BusValue, bus_message};
use super::frames::{Prepared, reader};
use super::{ClockChoice, IN_FLIGHT, ImportReport, Plan, Sequence};
use crate::error::Error;
use crate::files::Output;
use crate::import::{ImportError, LogOut};
use crate::pipeline::Progress;

impl Plan {
    /// Camera frames to import.
    pub fn frame_count(&self) -> u64 {
        self.frames.len() as u64
    }

    /// The sequence chosen.
    pub fn sequence(&self) -> &Sequence {
        &self.sequence
    }

    /// Writes the log: frames one at a time, merged with the bus samples in time order,
    /// to the output file (through a temporary file), an object (a multipart upload
    /// completed at the end) or, for `-`, to standard output.
    pub fn write(self, progress: &dyn Progress) -> Result<ImportReport, ImportError> {
        let spec = self.output.display().to_string();
        let (out, sink) = Output::create(&spec)?;
        let mut options = self.write_options.clone();
        if !out.seekable() {
            options = options.disable_seeking(true);
        }
        let name = out.name().to_string();
        match self.write_into(sink, options, &name, progress) {
            Ok((report, sink)) => {
                out.commit(sink)?;
                Ok(report)
            }
            Err(ImportError::Harl(e)) => Err(ImportError::Harl(out.explain(e))),
            Err(e) => Err(e),
        }
    }

    fn write_into<W: std::io::Write + std::io::Seek>(
        &self,
        sink: W,
        options: mcap::WriteOptions,
        out_name: &str,
        progress: &dyn Progress,
    ) -> Result<(ImportReport, W), ImportError> {
        let log = LogOut::new(
            sink,
            options,
            out_name,
            self.sequence.labels_dir.is_some(),
            self.bus.is_some(),
        )?;
        let frame_id = format!("cam_{}", self.camera);
        let (report, log) = std::thread::scope(|s| {
            let (tx, rx) = sync_channel(IN_FLIGHT);
            let plan = self;
            let id = frame_id.as_str();
            let handle = std::thread::Builder::new()
                .name("harl-a2d2-read".into())
                .spawn_scoped(s, move || reader(plan, id, tx))
                .map_err(|e| ImportError::Usage(format!("cannot start the reader thread: {e}")))?;
            let written = self.write_frames(log, rx, &frame_id, progress);
            handle.join().map_err(|_| {
                ImportError::Usage("internal error: the frame reader panicked".into())
            })?;
            written
        })?;
        let metadata = self.metadata(&report);
        let sink = log.finish("a2d2", metadata)?;
        Ok((report, sink))
    }

    fn write_frames<W: std::io::Write + std::io::Seek>(
        &self,
        mut log: LogOut<W>,
        rx: Receiver<Result<Prepared, ImportError>>,
        frame_id: &str,
        progress: &dyn Progress,
    ) -> Result<(ImportReport, LogOut<W>), ImportError> {
        let mut report = ImportReport {
            sequence: self.sequence.name.clone(),
            package: self.sequence.package.clone(),
            ..ImportReport::default()
        };
        let empty = Vec::new();
        let events = self.bus.as_ref().map_or(&empty, |b| &b.events);
        let mut events = events.iter().peekable();
        let channels = log.channels;
        let put_event = |log: &mut LogOut<W>, e: &BusEvent| -> Result<(), Error> {
            let Some(bus) = channels.bus else {
                return Ok(());
            };
            let channel = match e.value {
                BusValue::Speed { .. } => bus.speed,
                BusValue::Acceleration(_) => bus.imu,
                BusValue::Control { .. } => bus.control,
            };
            log.put(channel, e.t_ns, bus_message(e.value).as_bytes())
        };
        let mut bus_messages = 0u64;
        for prepared in rx {
            let p = prepared?;
            while let Some(e) = events.peek()
                && e.t_ns < p.t_ns
            {
                put_event(&mut log, e)?;
                bus_messages += 1;
                events.next();
            }
            if report.frames == 0 {
                let calib = self.calibration.message(p.t_ns, frame_id);
                log.put(channels.calibration, p.t_ns, &calib)?;
            }
            log.put(channels.camera, p.t_ns, &p.image)?;
            if let (Some(channel), Some(map)) = (channels.semantic, &p.semantic) {
                log.put(channel, p.t_ns, map)?;
                report.labelled += 1;
            }
            report.frames += 1;
            if p.unknown.pixels > 0 {
                report.frames_with_unknown += 1;
                report.unknown.merge(&p.unknown);
            }
            progress.advance(report.frames, p.t_ns);
        }
        if report.frames != self.frame_count() {
            return Err(ImportError::Usage(format!(
                "internal error: {} of {} frames read",
                report.frames,
                self.frame_count()
            )));
        }
        for e in events {
            put_event(&mut log, e)?;
            bus_messages += 1;
        }
        report.bus_messages = bus_messages;
        if self.sequence.labels_dir.is_some() {
            report.frames_without_label = report.frames - report.labelled;
            if report.frames_without_label > 0 {
                tracing::warn!(
                    "{}: {} of {} frames have no label image: they have no semantic map",
                    self.sequence
                        .labels_dir
                        .as_ref()
                        .map_or(String::new(), |d| d.display().to_string()),
                    report.frames_without_label,
                    report.frames
                );
            }
        }
        report.bus_clock = self.clock;
        report.frames_outside_bus = self.clock.map_or(0, |c| c.frames_outside);
        if report.frames_outside_bus > 0 {
            tracing::warn!(
                "{} of {} frames lie more than 0.5 s outside the bus signals' time range ({}): they get no speed; is --bus-clock-offset-s right for this sequence?",
                report.frames_outside_bus,
                report.frames,
                self.clock.map_or(String::new(), |c| c.describe())
            );
        }
        Ok((report, log))
    }

    fn metadata(&self, report: &ImportReport) -> BTreeMap<String, String> {
        let mut m = BTreeMap::new();
        let mut put = |k: &str, v: String| {
            m.insert(k.to_string(), v);
        };
        let path = |p: &Path| p.display().to_string();
        put("importer", "harl import a2d2".into());
        put("version", env!("CARGO_PKG_VERSION").into());
        put("clock", "cameras (cam_tstamp)".into());
        let offset_s = self.clock.map_or(0.0, |c| c.offset_s);
        put(
            "clock_detail",
            format!(
                "log_time = publish_time = nanoseconds: frames cam_tstamp (microseconds) x 1000; bus signal timestamps (microseconds) {offset_s:+} s, x 1000"
            ),
        );
        put("bus_clock_offset_s", offset_s.to_string());
        put(
            "bus_clock",
            match self.clock.map(|c| c.choice) {
                None => "none (no bus signals)",
                Some(ClockChoice::Given) => "given (--bus-clock-offset-s)",
                Some(ClockChoice::SameClock) => "same clock as the cameras",
                Some(ClockChoice::Detected { .. }) => "detected (UTC to TAI)",
            }
            .into(),
        );
        put(
            "bus_clock_detail",
            self.clock.map_or("no bus signals".into(), |c| c.describe()),
        );
        put("source", path(&self.source));
        put("sequence", self.sequence.name.clone());
        put("sequence_dir", path(&self.sequence.dir));
        put("package", self.sequence.package.clone().unwrap_or_default());
        put("camera", self.camera.clone());
        put("class_map", self.classes.name.clone());
        put("class_map_source", self.classes.source.clone());
        put("class_map_sha256", self.classes.sha256.clone());
        put(
            "class_list",
            self.class_list.as_deref().map_or("none".into(), path),
        );
        put("frames", report.frames.to_string());
        put("labelled_frames", report.labelled.to_string());
        put(
            "frames_without_label",
            report.frames_without_label.to_string(),
        );
        put("unknown_colour_pixels", report.unknown.pixels.to_string());
        put(
            "unknown_colours",
            serde_json::Value::Object(
                report
                    .unknown
                    .colours()
                    .into_iter()
                    .map(|(c, n)| (c, n.into()))
                    .collect(),
            )
            .to_string(),
        );
        put(
            "unknown_colour_pixels_untracked",
            report.unknown.other_pixels.to_string(),
        );
        put(
            "frames_with_unknown_colours",
            report.frames_with_unknown.to_string(),
        );
        if let (Some(first), Some(last)) = (self.frames.first(), self.frames.last()) {
            put("first_frame_ns", first.t_ns.to_string());
            put("last_frame_ns", last.t_ns.to_string());
        }
        match &self.bus {
            Some(bus) => {
                put("bus_signals", path(&bus.file));
                put("speed_samples", bus.speed_samples.to_string());
                put("acceleration_samples", bus.acceleration_samples.to_string());
                put("control_messages", bus.control_messages.to_string());
            }
            None => put("bus_signals", "none".into()),
        }
        put(
            "frames_outside_bus_range",
            report.frames_outside_bus.to_string(),
        );
        put("action_mapping", self.action.describe());
        put(
            "brake_threshold_bar",
            self.action.brake_threshold_bar.to_string(),
        );
        put("full_brake_bar", self.action.full_brake_bar.to_string());
        put("full_pedal_pct", self.action.full_pedal_pct.to_string());
        let c = &self.calibration;
        put("cams_lidars", path(&c.file));
        put("lens", c.lens.clone());
        put("cam_matrix_original", c.original.to_string());
        put("distortion", c.distortion.to_string());
        put(
            "calibration_note",
            "/camera/calibration: K = CamMatrix (the undistorted camera), D = 0; frames are stored as recorded, described by cam_matrix_original and distortion".into(),
        );
        m
    }
}
