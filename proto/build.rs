// Generates the protobuf and tonic code with the protoc that protoc-bin-vendored
// ships, so no system protoc is needed; and the schemas of the episode files' channels
// (Foxglove's standard ones and flywheel's `/step`), with their FileDescriptorSet (what
// an MCAP schema record holds).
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
        .file_descriptor_set_path(out.join("episode.fds"))
        .compile_protos(
            &["foxglove/JointStates.proto", "foxglove/CompressedImage.proto", "flywheel/episode.proto"],
            &[std::path::Path::new("."), well_known.as_path()],
        )?;
    // Every episode file carries this set in each schema record, twice (in its chunk
    // and, uncompressed, in its summary): without the .proto files' comments (the
    // source info, which no descriptor pool needs) it is a fraction of the size.
    use prost::Message;
    let path = out.join("episode.fds");
    let mut set = prost_types::FileDescriptorSet::decode(std::fs::read(&path)?.as_slice())?;
    for file in &mut set.file {
        file.source_code_info = None;
    }
    std::fs::write(&path, set.encode_to_vec())?;
    Ok(())
}
