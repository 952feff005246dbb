//! Every record of a log file as a stream, each message with its channel (topic,
//! message encoding, schema): what the commands that read harl's output (`quality`,
//! `compare`, `report`, harl-train's dataset) walk through. A log is a path or, with the
//! `cloud` feature, an object URL (streamed), or any byte source ([`each_in`]).

use std::collections::{BTreeMap, HashMap};
use std::io::Read;
use std::ops::ControlFlow;
use std::path::Path;
use std::sync::Arc;

use super::{Item, ReadError, RecordReader};
use crate::decode::Schema;
use crate::error::Error;

/// A channel of the log.
#[derive(Debug, Clone)]
pub struct Chan {
    /// The channel's id in this log.
    pub id: u16,
    /// Topic.
    pub topic: String,
    /// Message encoding.
    pub encoding: String,
    /// The channel's schema, if it has one.
    pub schema: Option<Schema>,
}

impl Chan {
    /// This channel's decoder in `role`; one harl cannot build is `file`'s error.
    pub fn decoder(
        &self,
        role: crate::decode::Role,
        config: &crate::config::Config,
        file: &str,
    ) -> Result<crate::decode::ChannelDecoder, Error> {
        crate::decode::ChannelDecoder::new(
            role,
            &self.topic,
            &self.encoding,
            self.schema.as_ref(),
            config,
        )
        .map_err(|source| Error::Decode {
            file: file.to_string(),
            source,
        })
    }
}

/// Every record of a log, with the channel of each message.
pub fn each(path: &Path, f: &mut dyn FnMut(Record<'_>) -> Result<(), Error>) -> Result<(), Error> {
    let file = path.display().to_string();
    let input = crate::files::open_input(&file)?.reader;
    each_in(
        std::io::BufReader::with_capacity(1 << 20, input),
        |source| Error::Read {
            file: file.clone(),
            source,
        },
        &mut |r| f(r).map(|()| ControlFlow::Continue(())),
    )
    .map(|_| ())
}

/// Every record of the log `source` holds, as [`each`] hands them on, until `f` breaks;
/// `read_error` makes a read failure into the caller's error. Messages on a channel the
/// log never declared are skipped. `Break` when `f` stopped the walk, `Continue` when
/// the log ended.
pub fn each_in<R: Read, E>(
    source: R,
    read_error: impl Fn(ReadError) -> E,
    f: &mut dyn FnMut(Record<'_>) -> Result<ControlFlow<()>, E>,
) -> Result<ControlFlow<()>, E> {
    let mut reader = RecordReader::new(source);
    let mut schemas: HashMap<u16, Schema> = HashMap::new();
    let mut channels: HashMap<u16, Chan> = HashMap::new();
    loop {
        let flow = match reader.next_item().map_err(&read_error)? {
            None => return Ok(ControlFlow::Continue(())),
            Some(Item::Schema {
                id,
                name,
                encoding,
                data,
            }) => {
                schemas.insert(
                    id,
                    Schema {
                        name,
                        encoding,
                        data,
                    },
                );
                ControlFlow::Continue(())
            }
            Some(Item::Channel {
                id,
                schema_id,
                topic,
                message_encoding,
                ..
            }) => {
                let chan = Chan {
                    id,
                    topic,
                    encoding: message_encoding,
                    schema: schemas.get(&schema_id).cloned(),
                };
                let flow = f(Record::Channel(&chan))?;
                channels.insert(id, chan);
                flow
            }
            Some(Item::Message { header, data }) => match channels.get(&header.channel_id) {
                Some(chan) => f(Record::Message(chan, header.log_time, &data))?,
                None => ControlFlow::Continue(()),
            },
            Some(Item::Metadata { name, metadata }) => f(Record::Metadata(&name, &metadata))?,
            Some(_) => ControlFlow::Continue(()),
        };
        if flow.is_break() {
            return Ok(flow);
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
