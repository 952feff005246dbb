//! Every record of a log file as a stream, each message with its channel (topic,
//! message encoding, schema): what the commands that read harl's output (`quality`,
//! `compare`, `report`) walk through. A log is a path or, with the `cloud` feature, an
//! object URL (streamed).

use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::sync::Arc;

use super::{Item, RecordReader};
use crate::decode::Schema;
use crate::error::Error;

/// A channel of the log.
#[derive(Debug, Clone)]
pub struct Chan {
    /// Topic.
    pub topic: String,
    /// Message encoding.
    pub encoding: String,
    /// The channel's schema, if it has one.
    pub schema: Option<Schema>,
}

/// Every record of a log, with the channel of each message.
pub fn each(path: &Path, f: &mut dyn FnMut(Record<'_>) -> Result<(), Error>) -> Result<(), Error> {
    let file = path.display().to_string();
    let input = crate::files::open_input(&file)?.reader;
    let mut reader = RecordReader::new(std::io::BufReader::with_capacity(1 << 20, input));
    let mut schemas: HashMap<u16, Schema> = HashMap::new();
    let mut channels: HashMap<u16, Chan> = HashMap::new();
    loop {
        match reader.next_item() {
            Ok(None) => return Ok(()),
            Err(source) => return Err(Error::Read { file, source }),
            Ok(Some(Item::Schema {
                id,
                name,
                encoding,
                data,
            })) => {
                schemas.insert(
                    id,
                    Schema {
                        name,
                        encoding,
                        data,
                    },
                );
            }
            Ok(Some(Item::Channel {
                id,
                schema_id,
                topic,
                message_encoding,
                ..
            })) => {
                let chan = Chan {
                    topic,
                    encoding: message_encoding,
                    schema: schemas.get(&schema_id).cloned(),
                };
                f(Record::Channel(&chan))?;
                channels.insert(id, chan);
            }
            Ok(Some(Item::Message { header, data })) => {
                if let Some(chan) = channels.get(&header.channel_id) {
                    f(Record::Message(chan, header.log_time, &data))?;
                }
            }
            Ok(Some(Item::Metadata { name, metadata })) => f(Record::Metadata(&name, &metadata))?,
            Ok(Some(_)) => {}
        }
    }
}

/// A record [`each`] hands on.
pub enum Record<'a> {
    /// A channel, as it is declared.
    Channel(&'a Chan),
    /// A message: its channel, log_time and bytes.
    Message(&'a Chan, u64, &'a Arc<[u8]>),
    /// A metadata record: its name and pairs.
    Metadata(&'a str, &'a BTreeMap<String, String>),
}
