//! Scalars by dotted field path, from `protobuf` messages (decoded dynamically from the
//! log's FileDescriptorSet) and `json` messages.

use prost_reflect::{
    DescriptorPool, DynamicMessage, FieldDescriptor, Kind, MessageDescriptor, Value,
};

use super::{DecodeError, Schema};

/// The message descriptor of a protobuf channel, or why it has none.
pub fn protobuf_message(
    topic: &str,
    message_encoding: &str,
    schema: Option<&Schema>,
    what: &str,
) -> Result<MessageDescriptor, DecodeError> {
    if message_encoding != "protobuf" {
        return Err(DecodeError::channel(
            topic,
            format!("{what} in message encoding `protobuf`"),
            format!("`{message_encoding}`"),
        ));
    }
    let schema =
        schema.ok_or_else(|| DecodeError::channel(topic, "a protobuf schema", "no schema"))?;
    descriptor(topic, schema)
}

fn descriptor(topic: &str, schema: &Schema) -> Result<MessageDescriptor, DecodeError> {
    if schema.encoding != "protobuf" {
        return Err(DecodeError::channel(
            topic,
            "schema encoding `protobuf`",
            format!("`{}`", schema.encoding),
        ));
    }
    let pool = DescriptorPool::decode(schema.data.as_ref()).map_err(|e| {
        DecodeError::channel(
            topic,
            format!("schema `{}` as a FileDescriptorSet", schema.name),
            e.to_string(),
        )
    })?;
    pool.get_message_by_name(&schema.name).ok_or_else(|| {
        DecodeError::channel(
            topic,
            format!("message `{}` in its FileDescriptorSet", schema.name),
            "no such message",
        )
    })
}

/// Named top-level fields of a protobuf message.
pub struct ProtoFields {
    desc: MessageDescriptor,
    /// The fields, in the order asked for.
    pub fields: Vec<FieldDescriptor>,
}

impl ProtoFields {
    /// Looks up `names` in `desc`; all must exist.
    pub fn new(topic: &str, desc: MessageDescriptor, names: &[&str]) -> Result<Self, DecodeError> {
        let fields = names
            .iter()
            .map(|name| {
                desc.get_field_by_name(name).ok_or_else(|| {
                    DecodeError::channel(
                        topic,
                        format!("a field `{name}` in `{}`", desc.full_name()),
                        "no such field",
                    )
                })
            })
            .collect::<Result<_, _>>()?;
        Ok(Self { desc, fields })
    }

    /// Decodes one message.
    pub fn decode(
        &self,
        topic: &str,
        log_time: u64,
        data: &[u8],
    ) -> Result<DynamicMessage, DecodeError> {
        DynamicMessage::decode(self.desc.clone(), data).map_err(|e| {
            DecodeError::message(
                topic,
                log_time,
                format!("a `{}`", self.desc.full_name()),
                e.to_string(),
            )
        })
    }
}

fn as_number(v: &Value) -> Option<f64> {
    match v {
        Value::F64(x) => Some(*x),
        Value::F32(x) => Some(f64::from(*x)),
        Value::I32(x) => Some(f64::from(*x)),
        Value::U32(x) => Some(f64::from(*x)),
        Value::I64(x) => Some(*x as f64),
        Value::U64(x) => Some(*x as f64),
        Value::Bool(b) => Some(f64::from(u8::from(*b))),
        Value::EnumNumber(x) => Some(f64::from(*x)),
        _ => None,
    }
}

/// A numeric (or bool) field of `msg` as f64.
pub fn number(msg: &DynamicMessage, field: &FieldDescriptor) -> Option<f64> {
    as_number(&msg.get_field(field))
}

/// A repeated numeric field of `msg`.
pub fn doubles(msg: &DynamicMessage, field: &FieldDescriptor) -> Vec<f64> {
    match msg.get_field(field).as_ref() {
        Value::List(items) => items.iter().filter_map(as_number).collect(),
        other => as_number(other).into_iter().collect(),
    }
}

fn is_scalar(kind: &Kind) -> bool {
    matches!(
        kind,
        Kind::Double
            | Kind::Float
            | Kind::Int32
            | Kind::Int64
            | Kind::Uint32
            | Kind::Uint64
            | Kind::Sint32
            | Kind::Sint64
            | Kind::Fixed32
            | Kind::Fixed64
            | Kind::Sfixed32
            | Kind::Sfixed64
            | Kind::Bool
            | Kind::Enum(_)
    )
}

/// Reads one scalar by field path.
pub enum ScalarDecoder {
    /// A protobuf channel: the resolved path of fields.
    Protobuf {
        /// The message type.
        desc: MessageDescriptor,
        /// Fields from the top message down to the scalar.
        path: Vec<FieldDescriptor>,
    },
    /// A JSON channel: the object keys.
    Json {
        /// Keys from the top object down to the scalar.
        path: Vec<String>,
    },
}

impl ScalarDecoder {
    /// Resolves `path` against the channel's schema (protobuf), or keeps it (json).
    pub fn new(
        topic: &str,
        message_encoding: &str,
        schema: Option<&Schema>,
        path: &str,
    ) -> Result<Self, DecodeError> {
        match message_encoding {
            "json" => Ok(Self::Json {
                path: path.split('.').map(str::to_string).collect(),
            }),
            "protobuf" => {
                let desc = protobuf_message(topic, message_encoding, schema, "a scalar field")?;
                let mut fields = Vec::new();
                let mut current = desc.clone();
                let parts: Vec<&str> = path.split('.').collect();
                for (i, name) in parts.iter().enumerate() {
                    let field = current.get_field_by_name(name).ok_or_else(|| {
                        DecodeError::channel(
                            topic,
                            format!("a field `{path}` in `{}`", desc.full_name()),
                            format!("no field `{name}` in `{}`", current.full_name()),
                        )
                    })?;
                    let last = i + 1 == parts.len();
                    match (field.kind(), last) {
                        (Kind::Message(m), false) if !field.is_list() && !field.is_map() => {
                            current = m
                        }
                        (kind, true) if is_scalar(&kind) && !field.is_list() => {}
                        (kind, _) => {
                            return Err(DecodeError::channel(
                                topic,
                                format!("`{path}` to be a numeric field of `{}`", desc.full_name()),
                                format!("`{name}` of type {kind:?}"),
                            ));
                        }
                    }
                    fields.push(field);
                }
                Ok(Self::Protobuf { desc, path: fields })
            }
            other => Err(DecodeError::channel(
                topic,
                "message encoding `protobuf` or `json`",
                format!("`{other}`"),
            )),
        }
    }

    /// The scalar in one message.
    pub fn decode(&self, topic: &str, log_time: u64, data: &[u8]) -> Result<f64, DecodeError> {
        match self {
            Self::Protobuf { desc, path } => {
                let mut msg = DynamicMessage::decode(desc.clone(), data).map_err(|e| {
                    DecodeError::message(
                        topic,
                        log_time,
                        format!("a `{}`", desc.full_name()),
                        e.to_string(),
                    )
                })?;
                let (last, parents) = path.split_last().ok_or_else(|| {
                    DecodeError::message(topic, log_time, "a field path", "an empty path")
                })?;
                for field in parents {
                    msg = match msg.get_field(field).as_ref() {
                        Value::Message(m) => m.clone(),
                        _ => DynamicMessage::new(
                            field
                                .kind()
                                .as_message()
                                .cloned()
                                .unwrap_or_else(|| desc.clone()),
                        ),
                    };
                }
                let value = number(&msg, last).unwrap_or(0.0);
                finite(topic, log_time, value)
            }
            Self::Json { path } => {
                let value: serde_json::Value = serde_json::from_slice(data).map_err(|e| {
                    DecodeError::message(
                        topic,
                        log_time,
                        "a JSON object",
                        format!("invalid JSON: {e}"),
                    )
                })?;
                let mut v = &value;
                for key in path {
                    v = v.get(key).ok_or_else(|| {
                        DecodeError::message(
                            topic,
                            log_time,
                            format!("a field `{}`", path.join(".")),
                            "none",
                        )
                    })?;
                }
                let x = match v {
                    serde_json::Value::Number(n) => n.as_f64(),
                    serde_json::Value::Bool(b) => Some(f64::from(u8::from(*b))),
                    _ => None,
                };
                let x = x.ok_or_else(|| {
                    DecodeError::message(
                        topic,
                        log_time,
                        format!("`{}` to be a number", path.join(".")),
                        v.to_string(),
                    )
                })?;
                finite(topic, log_time, x)
            }
        }
    }
}

pub(super) fn finite(topic: &str, log_time: u64, x: f64) -> Result<f64, DecodeError> {
    if x.is_finite() {
        Ok(x)
    } else {
        Err(DecodeError::message(
            topic,
            log_time,
            "a finite number",
            x.to_string(),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    #[test]
    fn json_paths() {
        let d = ScalarDecoder::new("/imu", "json", None, "linear_acceleration.x").expect("decoder");
        let v = d
            .decode(
                "/imu",
                5,
                br#"{"linear_acceleration": {"x": -1.5, "y": 0}}"#,
            )
            .expect("value");
        assert_eq!(v, -1.5);
        let e = d
            .decode("/imu", 5, br#"{"linear_acceleration": {"y": 0}}"#)
            .unwrap_err();
        assert!(
            e.to_string().contains("/imu message at log_time 5 ns"),
            "{e}"
        );
        assert!(d.decode("/imu", 5, b"\xff").is_err());
        let b = ScalarDecoder::new("/c", "json", None, "collided").expect("decoder");
        assert_eq!(
            b.decode("/c", 0, br#"{"collided": true}"#).expect("bool"),
            1.0
        );
    }

    #[test]
    fn protobuf_paths_from_an_embedded_schema() {
        let schema = Schema {
            name: "harl.v1.RewardLabel".into(),
            encoding: "protobuf".into(),
            data: Arc::from(crate::proto::REWARD_LABEL_FDS),
        };
        let d = ScalarDecoder::new("/r", "protobuf", Some(&schema), "speed_mps").expect("decoder");
        let msg = crate::proto::harl::v1::RewardLabel {
            speed_mps: 7.25,
            ..Default::default()
        };
        let bytes = prost::Message::encode_to_vec(&msg);
        assert_eq!(d.decode("/r", 0, &bytes).expect("value"), 7.25);
        let nested = ScalarDecoder::new("/r", "protobuf", Some(&schema), "timestamp.seconds")
            .expect("nested");
        assert_eq!(nested.decode("/r", 0, &bytes).expect("value"), 0.0);
        assert!(ScalarDecoder::new("/r", "protobuf", Some(&schema), "speed").is_err());
        assert!(ScalarDecoder::new("/r", "protobuf", Some(&schema), "timestamp").is_err());
        assert!(d.decode("/r", 0, b"\xff\xff\xff").is_err());
        assert!(ScalarDecoder::new("/r", "cdr", None, "x").is_err());
    }
}
