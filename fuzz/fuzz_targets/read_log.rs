//! Arbitrary bytes as an MCAP log: the reader answers records or an error, never panics,
//! both as it decompresses chunks through the mcap crate and as it opens them itself
//! for the verbatim copy (raw-chunk mode).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let mut reader = harl::mcap_io::RecordReader::new(data);
    while let Ok(Some(_)) = reader.next_item() {}
    let mut raw = harl::mcap_io::RecordReader::with_raw_chunks(data);
    while let Ok(Some(_)) = raw.next_item() {}
});
