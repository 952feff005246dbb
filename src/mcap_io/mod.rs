//! MCAP in and out: a streaming record reader over any byte source ([`reader`]) and a
//! copy-through writer that adds harl's channels ([`writer`]), and the writer options
//! every log harl writes shares ([`write_options`]).

mod lengths;
pub mod options;
pub mod reader;
pub mod records;
pub mod summary;
pub mod verbatim;
pub mod walk;
pub mod writer;

pub use options::write_options;
pub use reader::{Item, RawChunk, ReadError, RecordReader};
pub use writer::{ChunkCopy, LogWriter};
