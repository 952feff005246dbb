//! The camera's calibration from cams_lidars.json, and the CameraCalibration message
//! written once at the start of the log.

use std::path::{Path, PathBuf};

use prost::Message as _;

use super::MAX_SIDE;
use crate::import::ImportError;
use crate::proto::{self, foxglove};

/// The camera's calibration from cams_lidars.json.
#[derive(Debug, Clone)]
pub(super) struct Calibration {
    pub(super) file: PathBuf,
    pub(super) width: u32,
    pub(super) height: u32,
    /// CamMatrix, row-major.
    pub(super) k: [f64; 9],
    pub(super) lens: String,
    pub(super) original: serde_json::Value,
    pub(super) distortion: serde_json::Value,
}

fn matrix(file: &Path, key: &str, v: Option<&serde_json::Value>) -> Result<[f64; 9], ImportError> {
    let found = v.map_or("nothing".to_string(), |v| v.to_string());
    let rows = v.and_then(|v| v.as_array()).filter(|r| r.len() == 3);
    let mut k = [0.0; 9];
    let mut ok = rows.is_some();
    for (r, row) in rows.into_iter().flatten().enumerate() {
        match row.as_array().filter(|c| c.len() == 3) {
            Some(cols) => {
                for (c, x) in cols.iter().enumerate() {
                    match x.as_f64() {
                        Some(x) => k[r * 3 + c] = x,
                        None => ok = false,
                    }
                }
            }
            None => ok = false,
        }
    }
    if ok && k[0] > 0.0 && k[4] > 0.0 {
        Ok(k)
    } else {
        Err(ImportError::invalid(
            file,
            key,
            "a 3x3 matrix of numbers with fx, fy > 0",
            found,
        ))
    }
}

pub(super) fn read_calibration(file: &Path, camera: &str) -> Result<Calibration, ImportError> {
    let bytes = crate::storage::tree::read(file).map_err(|e| ImportError::read(file, e))?;
    let value: serde_json::Value = serde_json::from_slice(&bytes)
        .map_err(|e| ImportError::invalid(file, "cams_lidars.json", "a JSON object", e))?;
    let cameras = value.get("cameras").and_then(|c| c.as_object());
    let Some(cam) = cameras.and_then(|c| c.get(camera)) else {
        let names: Vec<&str> = cameras
            .map(|c| c.keys().map(String::as_str).collect())
            .unwrap_or_default();
        return Err(ImportError::invalid(
            file,
            format!("cameras.{camera}"),
            "the camera's calibration",
            if names.is_empty() {
                "no cameras".to_string()
            } else {
                format!("cameras {}", names.join(", "))
            },
        ));
    };
    let key = |k: &str| format!("cameras.{camera}.{k}");
    let k = matrix(file, &key("CamMatrix"), cam.get("CamMatrix"))?;
    let resolution = cam.get("Resolution");
    let size = resolution
        .and_then(|r| r.as_array())
        .filter(|r| r.len() == 2)
        .and_then(|r| Some((r[0].as_u64()?, r[1].as_u64()?)))
        .filter(|&(w, h)| {
            (1..=u64::from(MAX_SIDE)).contains(&w) && (1..=u64::from(MAX_SIDE)).contains(&h)
        });
    let Some((width, height)) = size else {
        return Err(ImportError::invalid(
            file,
            key("Resolution"),
            "[width, height] in pixels",
            resolution.map_or("nothing".to_string(), |r| r.to_string()),
        ));
    };
    Ok(Calibration {
        file: file.to_path_buf(),
        width: width as u32,
        height: height as u32,
        k,
        lens: cam
            .get("Lens")
            .and_then(|l| l.as_str())
            .unwrap_or("")
            .to_string(),
        original: cam
            .get("CamMatrixOriginal")
            .cloned()
            .unwrap_or(serde_json::Value::Null),
        distortion: cam
            .get("Distortion")
            .cloned()
            .unwrap_or(serde_json::Value::Null),
    })
}

impl Calibration {
    /// The encoded foxglove.CameraCalibration for the first frame.
    pub(super) fn message(&self, t_ns: u64, frame_id: &str) -> Vec<u8> {
        let k = self.k.to_vec();
        foxglove::CameraCalibration {
            timestamp: Some(proto::timestamp(t_ns)),
            frame_id: frame_id.to_string(),
            width: self.width,
            height: self.height,
            // CamMatrix describes the undistorted camera; the frames are passed through
            // as recorded (README: "harl import a2d2").
            distortion_model: "plumb_bob".into(),
            d: vec![0.0; 5],
            k: k.clone(),
            r: vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: vec![
                k[0], k[1], k[2], 0.0, k[3], k[4], k[5], 0.0, k[6], k[7], k[8], 0.0,
            ],
        }
        .encode_to_vec()
    }
}
