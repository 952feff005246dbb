//! The mcap writer's options for every log harl writes, from the `[output]`
//! configuration.

use crate::config::{Compression, Output};

/// mcap write options from the `[output]` configuration and the thread count: one
/// thread compresses inline, more hand chunks to zstd's own workers.
pub fn write_options(output: &Output, threads: usize) -> mcap::WriteOptions {
    let compression = match output.compression {
        Compression::Zstd => Some(mcap::Compression::Zstd),
        Compression::Lz4 => Some(mcap::Compression::Lz4),
        Compression::None => None,
    };
    mcap::WriteOptions::new()
        .compression(compression)
        .chunk_size(Some(output.chunk_size))
        .compression_level(output.compression_level)
        .library(concat!("harl ", env!("CARGO_PKG_VERSION")))
        .compression_threads(if threads <= 1 { 0 } else { threads as u32 })
}
