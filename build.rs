//! Compiles `proto/` at build time with protox (no system `protoc`): Rust types through
//! prost-build, and one serialized FileDescriptorSet per written schema, embedded in the
//! logs harl writes so any MCAP reader can decode them.

use std::path::PathBuf;

/// (schema file, descriptor set file name in OUT_DIR)
const SCHEMAS: [(&str, &str); 6] = [
    ("harl/v1/reward.proto", "harl.v1.RewardLabel.fds"),
    // Every simulator message (harl.v1.VehicleSpeed, Imu, Actors, ...) is in this one file.
    ("harl/v1/sim.proto", "harl.v1.sim.fds"),
    (
        "foxglove/CompressedImage.proto",
        "foxglove.CompressedImage.fds",
    ),
    ("foxglove/RawImage.proto", "foxglove.RawImage.fds"),
    (
        "foxglove/CameraCalibration.proto",
        "foxglove.CameraCalibration.fds",
    ),
    (
        "foxglove/ImageAnnotations.proto",
        "foxglove.ImageAnnotations.fds",
    ),
];

fn main() -> Result<(), Box<dyn std::error::Error>> {
    println!("cargo:rerun-if-changed=proto");
    let out = PathBuf::from(std::env::var("OUT_DIR")?);

    for (file, fds_name) in SCHEMAS {
        let mut compiler = protox::Compiler::new(["proto"])?;
        compiler.include_imports(true).include_source_info(false);
        compiler.open_file(file)?;
        std::fs::write(out.join(fds_name), compiler.encode_file_descriptor_set())?;
    }

    let all = protox::compile(SCHEMAS.map(|(file, _)| file), ["proto"])?;
    prost_build::Config::new().compile_fds(all)?;
    Ok(())
}
