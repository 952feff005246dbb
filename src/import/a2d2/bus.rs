//! The vehicle bus: the four signals harl needs (speed, longitudinal acceleration,
//! accelerator pedal, brake pressure) from a sequence's bus_signals.json, the action
//! made from pedal and brake, and which clock the bus timestamps are on.

use std::io::BufReader;
use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::import::ImportError;

/// The action in [-1, 1] from accelerator pedal and brake pressure: braking (brake
/// pressure above `brake_threshold_bar`) gives `-min(brake / full_brake_bar, 1)`,
/// otherwise the pedal gives `min(pedal / full_pedal_pct, 1)`. Braking wins when both
/// are pressed.
#[derive(Debug, Clone, Copy, PartialEq, clap::Args)]
pub struct ActionMapping {
    /// Brake pressure (bar) above which the action is braking; below it the pressure
    /// is taken as noise or a foot resting on the pedal.
    #[arg(long, default_value_t = 1.0)]
    pub brake_threshold_bar: f64,
    /// Brake pressure (bar) that counts as full braking, action -1.
    #[arg(long, default_value_t = 100.0)]
    pub full_brake_bar: f64,
    /// Accelerator pedal position (percent; 100 = fully pressed) that counts as full
    /// throttle, action 1.
    #[arg(long, default_value_t = 100.0)]
    pub full_pedal_pct: f64,
}

impl Default for ActionMapping {
    fn default() -> Self {
        Self {
            brake_threshold_bar: 1.0,
            full_brake_bar: 100.0,
            full_pedal_pct: 100.0,
        }
    }
}

impl ActionMapping {
    /// Checks the thresholds make a mapping onto [-1, 1].
    pub fn validate(&self) -> Result<(), ImportError> {
        let usage = |flag: &str, expected: &str, v: f64| {
            Err(ImportError::Usage(format!(
                "--{flag}: expected {expected}, found {v}"
            )))
        };
        if !(self.full_brake_bar.is_finite() && self.full_brake_bar > 0.0) {
            return usage("full-brake-bar", "a number > 0", self.full_brake_bar);
        }
        if !(self.brake_threshold_bar.is_finite()
            && (0.0..self.full_brake_bar).contains(&self.brake_threshold_bar))
        {
            return usage(
                "brake-threshold-bar",
                "a number >= 0 and below --full-brake-bar",
                self.brake_threshold_bar,
            );
        }
        if !(self.full_pedal_pct > 0.0 && self.full_pedal_pct <= 100.0) {
            return usage(
                "full-pedal-pct",
                "a number in (0, 100]",
                self.full_pedal_pct,
            );
        }
        Ok(())
    }

    /// The action for a pedal position (percent) and a brake pressure (bar).
    pub fn action(&self, pedal_pct: f64, brake_bar: f64) -> f64 {
        if brake_bar > self.brake_threshold_bar {
            -(brake_bar / self.full_brake_bar).min(1.0)
        } else {
            (pedal_pct / self.full_pedal_pct).clamp(0.0, 1.0)
        }
    }

    /// The mapping in words, for the metadata record.
    pub fn describe(&self) -> String {
        format!(
            "brake_pressure > {} bar: -min(brake_pressure / {} bar, 1); else min(accelerator_pedal / {} %, 1) (0 when released)",
            self.brake_threshold_bar, self.full_brake_bar, self.full_pedal_pct
        )
    }
}

/// One sample of the bus.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) enum BusValue {
    Speed { kmh: f64 },
    Acceleration(f64),
    Control { action: f64, pedal: f64, brake: f64 },
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct BusEvent {
    pub(super) t_ns: u64,
    pub(super) value: BusValue,
}

/// The bus signals harl uses, merged into one time-ordered list.
#[derive(Debug, Clone)]
pub(super) struct Bus {
    pub(super) file: PathBuf,
    pub(super) events: Vec<BusEvent>,
    pub(super) speed_samples: u64,
    pub(super) acceleration_samples: u64,
    pub(super) control_messages: u64,
    /// First and last speed sample, ns.
    pub(super) speed_range: Option<(u64, u64)>,
}

/// The bus signals file: only the four signals harl needs are kept; serde skips the
/// rest without building them.
#[derive(Deserialize)]
struct BusFile {
    vehicle_speed: Option<Signal>,
    acceleration_x: Option<Signal>,
    accelerator_pedal: Option<Signal>,
    brake_pressure: Option<Signal>,
}

#[derive(Deserialize)]
struct Signal {
    unit: Option<String>,
    /// [t_us, value] pairs.
    values: Vec<(u64, f64)>,
}

fn signal(
    file: &Path,
    name: &str,
    unit: &str,
    s: Option<Signal>,
) -> Result<Option<Vec<(u64, f64)>>, ImportError> {
    let Some(s) = s else {
        return Ok(None);
    };
    if s.unit.as_deref() != Some(unit) {
        return Err(ImportError::invalid(
            file,
            format!("{name}.unit"),
            unit,
            s.unit.map_or("null".to_string(), |u| format!("{u:?}")),
        ));
    }
    let mut out = Vec::with_capacity(s.values.len());
    for (t_us, v) in s.values {
        let t_ns = t_us.checked_mul(1000).ok_or_else(|| {
            ImportError::invalid(
                file,
                format!("{name}.values"),
                "timestamps in microseconds before the year 2554",
                t_us,
            )
        })?;
        out.push((t_ns, v));
    }
    out.sort_by_key(|&(t, _)| t);
    Ok(Some(out))
}

/// Reads the signals harl needs, on the bus's own clock (see [`choose_clock`]).
pub(super) fn read_bus(file: &Path, mapping: &ActionMapping) -> Result<Bus, ImportError> {
    let f = crate::storage::tree::open(file).map_err(|e| ImportError::read(file, e))?;
    let parsed: BusFile =
        serde_json::from_reader(BufReader::with_capacity(1 << 20, f)).map_err(|e| {
            ImportError::invalid(
                file,
                "bus signals",
                "{\"<signal>\": {\"unit\": ..., \"values\": [[t_us, value], ...]}, ...}",
                e,
            )
        })?;
    let required = |name: &str, s: Option<Vec<(u64, f64)>>| {
        s.ok_or_else(|| ImportError::invalid(file, name, "a signal {\"unit\", \"values\"}", "none"))
    };
    let speed = required(
        "vehicle_speed",
        signal(
            file,
            "vehicle_speed",
            "Unit_KiloMeterPerHour",
            parsed.vehicle_speed,
        )?,
    )?;
    let acceleration = required(
        "acceleration_x",
        signal(
            file,
            "acceleration_x",
            "Unit_MeterPerSeconSquar",
            parsed.acceleration_x,
        )?,
    )?;
    let pedal = signal(
        file,
        "accelerator_pedal",
        "Unit_PerCent",
        parsed.accelerator_pedal,
    )?;
    let brake = signal(file, "brake_pressure", "Unit_Bar", parsed.brake_pressure)?;
    let control = match (&pedal, &brake) {
        (Some(p), Some(b)) => control_events(p, b, mapping),
        _ => {
            tracing::warn!(
                "{}: no {}: the log gets no /vehicle/control (action)",
                file.display(),
                if pedal.is_none() {
                    "accelerator_pedal"
                } else {
                    "brake_pressure"
                }
            );
            Vec::new()
        }
    };
    let speed_range = speed.first().zip(speed.last()).map(|(a, b)| (a.0, b.0));
    let mut events: Vec<BusEvent> =
        Vec::with_capacity(speed.len() + acceleration.len() + control.len());
    events.extend(speed.iter().map(|&(t_ns, kmh)| BusEvent {
        t_ns,
        value: BusValue::Speed { kmh },
    }));
    events.extend(acceleration.iter().map(|&(t_ns, a)| BusEvent {
        t_ns,
        value: BusValue::Acceleration(a),
    }));
    let control_messages = control.len() as u64;
    events.extend(control);
    // Stable: at one time, speed before acceleration before control.
    events.sort_by_key(|e| e.t_ns);
    Ok(Bus {
        file: file.to_path_buf(),
        events,
        speed_samples: speed.len() as u64,
        acceleration_samples: acceleration.len() as u64,
        control_messages,
        speed_range,
    })
}

/// One control message at every time pedal or brake was sampled, from the latest
/// value of each (starting once both have been seen).
fn control_events(pedal: &[(u64, f64)], brake: &[(u64, f64)], m: &ActionMapping) -> Vec<BusEvent> {
    let mut out = Vec::with_capacity(pedal.len().max(brake.len()));
    let (mut i, mut j) = (0, 0);
    let (mut p, mut b) = (None, None);
    while i < pedal.len() || j < brake.len() {
        let t = match (pedal.get(i), brake.get(j)) {
            (Some(x), Some(y)) => x.0.min(y.0),
            (Some(x), None) => x.0,
            (None, Some(y)) => y.0,
            (None, None) => break,
        };
        while let Some(&(tp, v)) = pedal.get(i)
            && tp == t
        {
            p = Some(v);
            i += 1;
        }
        while let Some(&(tb, v)) = brake.get(j)
            && tb == t
        {
            b = Some(v);
            j += 1;
        }
        if let (Some(pedal), Some(brake)) = (p, b) {
            out.push(BusEvent {
                t_ns: t,
                value: BusValue::Control {
                    action: m.action(pedal, brake),
                    pedal,
                    brake,
                },
            });
        }
    }
    out
}

pub(super) fn bus_message(value: BusValue) -> String {
    match value {
        BusValue::Speed { kmh } => {
            format!(r#"{{"speed_mps":{},"vehicle_speed_kmh":{kmh}}}"#, kmh / 3.6)
        }
        BusValue::Acceleration(a) => format!(r#"{{"linear_acceleration":{{"x":{a}}}}}"#),
        BusValue::Control {
            action,
            pedal,
            brake,
        } => format!(
            r#"{{"action":{action},"accelerator_pedal_pct":{pedal},"brake_pressure_bar":{brake}}}"#
        ),
    }
}

/// The shift tried when none is given and the frames fall outside the bus signals' time
/// range as they are: TAI - UTC since 2017 (37 leap seconds), for bus signals on UTC
/// and cameras on TAI, as A2D2's documentation describes them.
pub const LEAP_SECONDS_S: f64 = 37.0;
/// A frame this close to the bus signals' time range still counts as inside it (the
/// aligner's gap for interpolation).
const MARGIN_NS: i128 = 500_000_000;

/// How the bus timestamps were put on the cameras' clock.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ClockChoice {
    /// `--bus-clock-offset-s` gave the shift.
    Given,
    /// No shift: the frames fall inside the bus signals' time range as they are.
    SameClock,
    /// Unshifted, fewer frames (this many) fall inside the bus signals' time range than
    /// shifted by [`LEAP_SECONDS_S`].
    Detected {
        /// Frames inside the range without a shift.
        unshifted_inside: u64,
    },
}

/// The shift applied to the bus timestamps, why, and how many frames still lie outside
/// the bus signals' time range.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BusClock {
    /// Seconds added to every bus timestamp.
    pub offset_s: f64,
    /// Where the shift came from.
    pub choice: ClockChoice,
    /// Frames more than half a second outside the bus signals' time range, shifted.
    pub frames_outside: u64,
}

impl BusClock {
    /// The choice in words, for the summary line and the metadata record.
    pub fn describe(&self) -> String {
        match self.choice {
            ClockChoice::Given => format!(
                "bus timestamps shifted by {:+} s (--bus-clock-offset-s)",
                self.offset_s
            ),
            ClockChoice::SameClock => {
                "bus timestamps on the cameras' clock as they are (no shift)".to_string()
            }
            ClockChoice::Detected { unshifted_inside } => format!(
                "bus timestamps shifted by {:+} s onto the cameras' clock (UTC to TAI): unshifted, {unshifted_inside} frames fell inside the bus signals' time range",
                self.offset_s
            ),
        }
    }
}

fn frames_inside(frames_ns: &[u64], range_ns: (u64, u64), offset_ns: i128) -> u64 {
    let first = i128::from(range_ns.0) + offset_ns - MARGIN_NS;
    let last = i128::from(range_ns.1) + offset_ns + MARGIN_NS;
    frames_ns
        .iter()
        .filter(|&&t| (first..=last).contains(&i128::from(t)))
        .count() as u64
}

fn seconds_to_ns(s: f64) -> i128 {
    (s * 1e9).round() as i128
}

/// Chooses the shift of the bus clock: `given`, or else no shift unless a shift of
/// [`LEAP_SECONDS_S`] puts more frames inside the bus signals' time range. Fails when no
/// frame falls inside it, naming both time ranges.
pub(super) fn choose_clock(
    bus: &Bus,
    frames_ns: &[u64],
    given: Option<f64>,
) -> Result<BusClock, ImportError> {
    let (Some(range), Some(&first_frame), Some(&last_frame)) =
        (bus.speed_range, frames_ns.first(), frames_ns.last())
    else {
        return Ok(BusClock {
            offset_s: given.unwrap_or(0.0),
            choice: given.map_or(ClockChoice::SameClock, |_| ClockChoice::Given),
            frames_outside: 0,
        });
    };
    let n = frames_ns.len() as u64;
    let (offset_s, choice, inside) = match given {
        Some(s) => (
            s,
            ClockChoice::Given,
            frames_inside(frames_ns, range, seconds_to_ns(s)),
        ),
        None => {
            let same = frames_inside(frames_ns, range, 0);
            let leap = frames_inside(frames_ns, range, seconds_to_ns(LEAP_SECONDS_S));
            if leap > same {
                let choice = ClockChoice::Detected {
                    unshifted_inside: same,
                };
                (LEAP_SECONDS_S, choice, leap)
            } else {
                (0.0, ClockChoice::SameClock, same)
            }
        }
    };
    if inside == 0 {
        let us = |t: u64| t / 1000;
        let tried = match given {
            Some(s) => format!("shifted by {s:+} s (--bus-clock-offset-s)"),
            None => format!("unshifted and shifted by {LEAP_SECONDS_S:+} s"),
        };
        return Err(ImportError::invalid(
            &bus.file,
            "vehicle_speed timestamps",
            format!(
                "a time range overlapping the camera frames' ({}..{} us), {tried}",
                us(first_frame),
                us(last_frame)
            ),
            format!(
                "{}..{} us; give --bus-clock-offset-s SECONDS if the two clocks differ by another amount",
                us(range.0),
                us(range.1)
            ),
        ));
    }
    Ok(BusClock {
        offset_s,
        choice,
        frames_outside: n - inside,
    })
}

impl Bus {
    /// Adds `offset_s` to every timestamp.
    pub(super) fn shift(&mut self, offset_s: f64) -> Result<(), ImportError> {
        let offset = seconds_to_ns(offset_s);
        let file = &self.file;
        let moved = |t: u64| {
            u64::try_from(i128::from(t) + offset).map_err(|_| {
                ImportError::invalid(
                    file,
                    "bus timestamps",
                    format!("times that stay after 1970 when shifted by {offset_s:+} s"),
                    t / 1000,
                )
            })
        };
        for e in &mut self.events {
            e.t_ns = moved(e.t_ns)?;
        }
        if let Some((a, b)) = self.speed_range {
            self.speed_range = Some((moved(a)?, moved(b)?));
        }
        Ok(())
    }
}
#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn action_mapping_brakes_above_the_threshold_and_saturates() {
        let m = ActionMapping::default();
        assert_eq!(m.action(0.0, 0.0), 0.0);
        assert_eq!(m.action(25.0, 0.0), 0.25);
        assert_eq!(m.action(100.0, 0.5), 1.0);
        // At the threshold: still the pedal; above: braking, whatever the pedal.
        assert_eq!(m.action(30.0, 1.0), 0.3);
        assert_eq!(m.action(30.0, 40.0), -0.4);
        assert_eq!(m.action(0.0, 100.0), -1.0);
        assert_eq!(m.action(0.0, 250.0), -1.0);
        assert_eq!(m.action(120.0, 0.0), 1.0);
        let soft = ActionMapping {
            brake_threshold_bar: 5.0,
            full_brake_bar: 50.0,
            full_pedal_pct: 50.0,
        };
        assert_eq!(soft.action(0.0, 4.0), 0.0);
        assert_eq!(soft.action(0.0, 25.0), -0.5);
        assert_eq!(soft.action(25.0, 0.0), 0.5);
        assert_eq!(soft.action(80.0, 0.0), 1.0);
        for pedal in [0.0, 10.0, 50.0, 100.0] {
            for brake in [0.0, 1.0, 2.0, 60.0, 300.0] {
                assert!((-1.0..=1.0).contains(&m.action(pedal, brake)));
            }
        }
    }

    #[test]
    fn action_mapping_rejects_flags_that_do_not_map_onto_minus_one_to_one() {
        let bad = [
            ActionMapping {
                full_brake_bar: 0.0,
                ..Default::default()
            },
            ActionMapping {
                full_brake_bar: f64::NAN,
                ..Default::default()
            },
            ActionMapping {
                brake_threshold_bar: -1.0,
                ..Default::default()
            },
            ActionMapping {
                brake_threshold_bar: 100.0,
                ..Default::default()
            },
            ActionMapping {
                full_pedal_pct: 0.0,
                ..Default::default()
            },
            ActionMapping {
                full_pedal_pct: 150.0,
                ..Default::default()
            },
        ];
        for m in bad {
            let e = m.validate().expect_err("invalid");
            assert_eq!(e.kind(), crate::ErrorKind::Usage, "{e}");
            assert!(e.to_string().starts_with("--"), "{e}");
        }
        assert!(ActionMapping::default().validate().is_ok());
    }

    fn bus_with_speed(first_ns: u64, last_ns: u64) -> Bus {
        Bus {
            file: PathBuf::from("bus_signals.json"),
            events: Vec::new(),
            speed_samples: 2,
            acceleration_samples: 0,
            control_messages: 0,
            speed_range: Some((first_ns, last_ns)),
        }
    }

    const S: u64 = 1_000_000_000;

    #[test]
    fn the_bus_keeps_its_clock_when_the_frames_fall_inside_its_range() {
        let bus = bus_with_speed(100 * S, 200 * S);
        let frames: Vec<u64> = (0..10).map(|i| 150 * S + i * S / 10).collect();
        let c = choose_clock(&bus, &frames, None).expect("inside");
        assert_eq!(
            (c.offset_s, c.choice, c.frames_outside),
            (0.0, ClockChoice::SameClock, 0)
        );
        // Within the 0.5 s margin still counts; a tie (both shifts put every frame inside)
        // keeps the bus as it is.
        let long = bus_with_speed(0, 1000 * S);
        let c = choose_clock(&long, &frames, None).expect("inside");
        assert_eq!(c.choice, ClockChoice::SameClock);
        let c = choose_clock(&bus, &[200 * S + S / 2], None).expect("margin");
        assert_eq!(c.frames_outside, 0);
    }

    #[test]
    fn a_bus_37_s_behind_is_shifted_onto_the_cameras_clock() {
        let bus = bus_with_speed(100 * S, 110 * S);
        let frames: Vec<u64> = (0..50).map(|i| 138 * S + i * S / 10).collect();
        let c = choose_clock(&bus, &frames, None).expect("detected");
        assert_eq!(c.offset_s, LEAP_SECONDS_S);
        assert_eq!(
            c.choice,
            ClockChoice::Detected {
                unshifted_inside: 0
            }
        );
        assert_eq!(c.frames_outside, 0);
        // Partly inside unshifted, wholly inside shifted: the shift wins.
        let frames: Vec<u64> = (0..40).map(|i| 109 * S + i * S).collect();
        let c = choose_clock(&bus, &frames, None).expect("detected");
        assert_eq!(c.offset_s, LEAP_SECONDS_S);
        assert_eq!(
            c.choice,
            ClockChoice::Detected {
                unshifted_inside: 2
            }
        );
        assert_eq!(c.frames_outside, 40 - 11);
    }

    #[test]
    fn no_frame_inside_either_way_is_bad_input_naming_both_ranges() {
        let bus = bus_with_speed(100 * S, 110 * S);
        let e = choose_clock(&bus, &[5_000 * S, 5_001 * S], None).expect_err("outside");
        assert_eq!(e.kind(), crate::ErrorKind::BadInput);
        let m = e.to_string();
        assert!(
            m.starts_with("bus_signals.json: vehicle_speed timestamps"),
            "{m}"
        );
        assert!(
            m.contains("5000000000..5001000000 us") && m.contains("100000000..110000000 us"),
            "{m}"
        );
        // A given shift is used as it is, and fails the same way when it misses.
        let c = choose_clock(&bus, &[50 * S], Some(-55.0)).expect("given");
        assert_eq!((c.offset_s, c.choice), (-55.0, ClockChoice::Given));
        let e = choose_clock(&bus, &[50 * S], Some(0.0)).expect_err("given, outside");
        assert!(
            e.to_string()
                .contains("shifted by +0 s (--bus-clock-offset-s)"),
            "{e}"
        );
    }

    #[test]
    fn shifting_moves_every_event_and_refuses_times_before_1970() {
        let mut bus = bus_with_speed(10 * S, 20 * S);
        bus.events.push(BusEvent {
            t_ns: 15 * S,
            value: BusValue::Acceleration(0.5),
        });
        bus.shift(37.0).expect("shift");
        assert_eq!(bus.events[0].t_ns, 52 * S);
        assert_eq!(bus.speed_range, Some((47 * S, 57 * S)));
        assert!(bus.shift(-100.0).is_err());
    }

    #[test]
    fn control_follows_the_latest_pedal_and_brake_once_both_are_known() {
        let m = ActionMapping::default();
        let pedal = [(10, 20.0), (30, 0.0)];
        let brake = [(20, 0.0), (30, 50.0), (40, 0.0)];
        let got: Vec<(u64, f64)> = control_events(&pedal, &brake, &m)
            .into_iter()
            .map(|e| match e.value {
                BusValue::Control { action, .. } => (e.t_ns, action),
                _ => panic!("not control"),
            })
            .collect();
        assert_eq!(got, vec![(20, 0.2), (30, -0.5), (40, 0.0)]);
    }

    #[test]
    fn bus_messages_carry_the_fields_harl_label_reads() {
        let speed: serde_json::Value =
            serde_json::from_str(&bus_message(BusValue::Speed { kmh: 36.0 })).expect("json");
        assert_eq!(speed["speed_mps"], 10.0);
        assert_eq!(speed["vehicle_speed_kmh"], 36.0);
        let imu: serde_json::Value =
            serde_json::from_str(&bus_message(BusValue::Acceleration(-0.5))).expect("json");
        assert_eq!(imu["linear_acceleration"]["x"], -0.5);
        let control: serde_json::Value = serde_json::from_str(&bus_message(BusValue::Control {
            action: -0.25,
            pedal: 0.0,
            brake: 25.0,
        }))
        .expect("json");
        assert_eq!(control["action"], -0.25);
    }
}
