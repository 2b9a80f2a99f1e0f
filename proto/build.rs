// Generates the protobuf and tonic code with the protoc that protoc-bin-vendored
// ships, so no system protoc is needed; and the Foxglove schemas of the episode files'
// standard channels, with their FileDescriptorSet (what an MCAP schema record holds).
fn main() -> Result<(), Box<dyn std::error::Error>> {
    let protoc = protoc_bin_vendored::protoc_bin_path()?;
    let mut config = tonic_prost_build::Config::new();
    config.protoc_executable(&protoc);
    tonic_prost_build::configure().compile_with_config(
        config,
        &["flywheel.proto", "policy.proto"],
        &["."],
    )?;
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    let well_known = protoc_bin_vendored::include_path()?;
    let mut foxglove = tonic_prost_build::Config::new();
    foxglove
        .protoc_executable(&protoc)
        .compile_well_known_types()
        .file_descriptor_set_path(out.join("foxglove.fds"))
        .compile_protos(
            &["foxglove/JointStates.proto", "foxglove/CompressedImage.proto"],
            &[std::path::Path::new("."), well_known.as_path()],
        )?;
    Ok(())
}
