//! MCAP in and out: a streaming record reader over any byte source ([`reader`]) and a
//! copy-through writer that adds harl's channels ([`writer`]).

mod lengths;
pub mod reader;
pub mod summary;
pub mod writer;

pub use reader::{Item, ReadError, RecordReader};
pub use writer::LogWriter;
