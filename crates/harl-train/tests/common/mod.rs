//! What the trainer's test binaries share.

use std::path::Path;
use std::sync::Arc;

use harl::pipeline::{LabelOptions, Quiet};

/// Labels the simulator log `sim` into `out` with ground-truth maps, as `harl label`
/// does by default.
pub fn label(sim: &Path, out: &Path) {
    label_as(sim, out, harl::label_codec::LabelEncoding::Protobuf);
}

/// [`label`] with the label channel in `encoding`.
pub fn label_as(sim: &Path, out: &Path, encoding: harl::label_codec::LabelEncoding) {
    let mut config = harl::Config::default();
    config.output.label_encoding = encoding;
    let label = LabelOptions {
        write_options: harl::mcap_io::write_options(&config.output),
        config,
        sidecar: false,
        recover: false,
        input_name: String::new(),
        summary: None,
        source: harl::segment::Source::GroundTruth,
        write_semantic: false,
        annotate: false,
        metadata: Default::default(),
        allow_empty: false,
    };
    let input = harl::files::open_input(sim.to_str().expect("utf-8 path")).expect("open");
    harl::files::label_paths(
        input,
        out.to_str().expect("utf-8 path"),
        label,
        Arc::new(Quiet),
    )
    .expect("label");
}
