//! Compiles the gRPC protocol with the protoc shipped by `protoc-bin-vendored`,
//! so a fresh machine needs no system protobuf compiler.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let protoc = protoc_bin_vendored::protoc_bin_path()?;
    std::env::set_var("PROTOC", protoc);
    let out_dir = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    tonic_prost_build::configure()
        .file_descriptor_set_path(out_dir.join("changedet_descriptor.bin"))
        .compile_protos(&["proto/changedet/v1/reference_map.proto"], &["proto"])?;
    println!("cargo:rerun-if-changed=proto");
    Ok(())
}
