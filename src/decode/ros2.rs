//! harl's roles read from ROS 2 channels (message encoding `cdr`, schema encoding
//! `ros2msg`): images from `sensor_msgs/msg/Image` and `sensor_msgs/msg/CompressedImage`
//! (or any message with their fields), intrinsics from `sensor_msgs/msg/CameraInfo`
//! (`k`, `height`), scalars by dotted field path.

use std::sync::Arc;

use super::cdr::{MsgSchema, Path, Value};
use super::image::{self, FrameImage, SharedBytes};
use super::{DecodeError, Schema};

/// The parsed schema of a `cdr` channel, or why it has none.
pub fn schema(topic: &str, schema: Option<&Schema>) -> Result<MsgSchema, DecodeError> {
    let schema =
        schema.ok_or_else(|| DecodeError::channel(topic, "a ros2msg schema", "no schema"))?;
    match schema.encoding.as_str() {
        "ros2msg" => {}
        "ros2idl" => {
            return Err(DecodeError::channel(
                topic,
                "schema encoding `ros2msg` (`ros2idl` schemas are not supported yet)",
                "`ros2idl`",
            ));
        }
        other => {
            return Err(DecodeError::channel(
                topic,
                "schema encoding `ros2msg` for message encoding `cdr`",
                format!("`{other}`"),
            ));
        }
    }
    let text = std::str::from_utf8(&schema.data).map_err(|_| {
        DecodeError::channel(
            topic,
            format!("schema `{}` as UTF-8 text", schema.name),
            "invalid UTF-8",
        )
    })?;
    MsgSchema::parse(&schema.name, text).map_err(|e| {
        DecodeError::channel(
            topic,
            format!("schema `{}` as a ros2msg definition", schema.name),
            e,
        )
    })
}

fn field(
    topic: &str,
    s: &MsgSchema,
    name: &str,
    ok: fn(&MsgSchema, &Path) -> bool,
    what: &str,
) -> Result<Path, DecodeError> {
    let path = s.path(name).map_err(|e| {
        DecodeError::channel(topic, format!("a field `{name}` in `{}`", s.name()), e)
    })?;
    if !ok(s, &path) {
        return Err(DecodeError::channel(
            topic,
            format!("field `{name}` of `{}` to be {what}", s.name()),
            format!("`{}`", s.type_of(&path)),
        ));
    }
    Ok(path)
}

fn read<'a>(
    topic: &str,
    log_time: u64,
    s: &MsgSchema,
    data: &'a [u8],
    paths: &[&Path],
) -> Result<Vec<Value<'a>>, DecodeError> {
    s.read(data, paths)
        .map_err(|e| DecodeError::message(topic, log_time, format!("a CDR `{}`", s.name()), e))
}

fn number(v: &Value<'_>) -> f64 {
    match v {
        Value::Number(x) => *x,
        _ => 0.0,
    }
}

fn text(topic: &str, log_time: u64, v: &Value<'_>, name: &str) -> Result<String, DecodeError> {
    match v {
        Value::Text(b) => std::str::from_utf8(b).map(str::to_string).map_err(|_| {
            DecodeError::message(
                topic,
                log_time,
                format!("`{name}` to be UTF-8"),
                "invalid UTF-8",
            )
        }),
        _ => Ok(String::new()),
    }
}

enum ImageLayout {
    Raw {
        width: Path,
        height: Path,
        encoding: Path,
        step: Option<Path>,
        data: Path,
    },
    Compressed {
        format: Path,
        data: Path,
    },
}

/// Images from a `cdr` channel.
pub struct ImageDecoder {
    schema: MsgSchema,
    layout: ImageLayout,
}

impl ImageDecoder {
    /// Recognises Image and CompressedImage by their fields.
    pub fn new(topic: &str, schema: MsgSchema) -> Result<Self, DecodeError> {
        let s = &schema;
        let layout = if s.has("width") && s.has("height") && s.has("encoding") && s.has("data") {
            ImageLayout::Raw {
                width: field(topic, s, "width", MsgSchema::is_number, "an integer")?,
                height: field(topic, s, "height", MsgSchema::is_number, "an integer")?,
                encoding: field(topic, s, "encoding", MsgSchema::is_text, "a string")?,
                step: if s.has("step") {
                    Some(field(topic, s, "step", MsgSchema::is_number, "an integer")?)
                } else {
                    None
                },
                data: field(topic, s, "data", MsgSchema::is_bytes, "a uint8 sequence")?,
            }
        } else if s.has("format") && s.has("data") {
            ImageLayout::Compressed {
                format: field(topic, s, "format", MsgSchema::is_text, "a string")?,
                data: field(topic, s, "data", MsgSchema::is_bytes, "a uint8 sequence")?,
            }
        } else {
            return Err(DecodeError::channel(
                topic,
                "sensor_msgs/msg/Image or sensor_msgs/msg/CompressedImage",
                format!("`{}`", s.name()),
            ));
        };
        Ok(Self { schema, layout })
    }

    /// Decodes one image message.
    pub fn decode(
        &self,
        topic: &str,
        log_time: u64,
        data: &Arc<[u8]>,
    ) -> Result<FrameImage, DecodeError> {
        let blob = |v: &Value<'_>| match v {
            Value::Bytes(b) => SharedBytes::of(data, b),
            _ => SharedBytes::default(),
        };
        match &self.layout {
            ImageLayout::Compressed { format, data: d } => {
                let v = read(topic, log_time, &self.schema, data, &[format, d])?;
                image::compressed(
                    topic,
                    log_time,
                    &text(topic, log_time, &v[0], "format")?,
                    blob(&v[1]),
                )
            }
            ImageLayout::Raw {
                width,
                height,
                encoding,
                step,
                data: d,
            } => {
                let mut paths = vec![width, height, d, encoding];
                paths.extend(step.iter());
                let v = read(topic, log_time, &self.schema, data, &paths)?;
                let int = |v: Option<&Value<'_>>| v.map_or(0.0, number).max(0.0) as u64;
                image::raw(
                    topic,
                    log_time,
                    [int(v.first()), int(v.get(1)), int(v.get(4))],
                    text(topic, log_time, &v[3], "encoding")?,
                    blob(&v[2]),
                )
            }
        }
    }
}

/// Camera intrinsics from a `cdr` channel (`sensor_msgs/msg/CameraInfo`: `k`, `height`).
pub struct CalibrationDecoder {
    schema: MsgSchema,
    height: Path,
    k: Path,
}

impl CalibrationDecoder {
    /// Finds `height` and `k` (or `K`).
    pub fn new(topic: &str, schema: MsgSchema) -> Result<Self, DecodeError> {
        let height = field(topic, &schema, "height", MsgSchema::is_number, "an integer")?;
        let k = field(
            topic,
            &schema,
            "k",
            MsgSchema::is_numbers,
            "a float64 array",
        )?;
        Ok(Self { schema, height, k })
    }

    /// The message's K and height.
    pub fn decode(
        &self,
        topic: &str,
        log_time: u64,
        data: &[u8],
    ) -> Result<(Vec<f64>, f64), DecodeError> {
        let v = read(
            topic,
            log_time,
            &self.schema,
            data,
            &[&self.height, &self.k],
        )?;
        let k = match &v[1] {
            Value::Numbers(k) => k.clone(),
            _ => Vec::new(),
        };
        Ok((k, number(&v[0])))
    }
}

/// One scalar by dotted path from a `cdr` channel.
pub struct ScalarDecoder {
    schema: MsgSchema,
    path: Path,
}

impl ScalarDecoder {
    /// Resolves `path` in the channel's schema; it must end at a number or bool.
    pub fn new(topic: &str, schema: MsgSchema, path: &str) -> Result<Self, DecodeError> {
        let path = field(
            topic,
            &schema,
            path,
            MsgSchema::is_number,
            "a numeric field",
        )?;
        Ok(Self { schema, path })
    }

    /// The scalar in one message; it must be finite, as for the other encodings.
    pub fn decode(&self, topic: &str, log_time: u64, data: &[u8]) -> Result<f64, DecodeError> {
        let v = read(topic, log_time, &self.schema, data, &[&self.path])?;
        super::scalar::finite(topic, log_time, v.first().map_or(0.0, number))
    }
}
