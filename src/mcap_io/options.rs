//! The mcap writer's options for every log harl writes, from the `[output]`
//! configuration.

use crate::config::{Compression, Output};

/// mcap write options from the `[output]` configuration. Chunks are compressed inline,
/// on the writer's thread: zstd's multi-threaded output differs from its inline output
/// (though not between worker counts), so a thread count here would make a log's bytes
/// depend on `--threads` and the machine's cores. On the 2-core machines measured,
/// inline was also the faster (README, "Output").
pub fn write_options(output: &Output) -> mcap::WriteOptions {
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
        .compression_threads(0)
}
