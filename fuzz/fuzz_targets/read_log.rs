//! Arbitrary bytes as an MCAP log: the reader answers records or an error, never panics.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let mut reader = harl::mcap_io::RecordReader::new(data);
    while let Ok(Some(_)) = reader.next_item() {}
});
