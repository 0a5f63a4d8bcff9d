//! Compiles the gRPC protocol with the protoc shipped by `protoc-bin-vendored`,
//! so a fresh machine needs no system protobuf compiler.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut config = tonic_prost_build::Config::new();
    config.protoc_executable(protoc_bin_vendored::protoc_bin_path()?);
    let out_dir = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    tonic_prost_build::configure()
        .file_descriptor_set_path(out_dir.join("changedet_descriptor.bin"))
        .compile_with_config(
            config,
            &["proto/changedet/v1/reference_map.proto", "proto/changedet/v1/detection.proto"],
            &["proto"],
        )?;
    println!("cargo:rerun-if-changed=proto");
    Ok(())
}
