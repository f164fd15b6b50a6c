//! Generates the gRPC code from `proto/` with a vendored protoc (no system protoc needed) and
//! writes the file descriptor set that server reflection serves.
use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let proto = "proto/sensloc/v1/localization.proto";
    println!("cargo:rerun-if-changed={proto}");
    // SAFETY: build scripts are single-threaded; prost-build reads PROTOC from the environment.
    unsafe { std::env::set_var("PROTOC", protoc_bin_vendored::protoc_bin_path()?) };
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    tonic_prost_build::configure()
        .file_descriptor_set_path(out.join("sensloc_descriptor.bin"))
        // The image travels as `Bytes` so that it reaches the localizer without a copy.
        .bytes(".sensloc.v1.LocalizeRequest.image")
        // Undecodable requests are INVALID_ARGUMENT, not tonic-prost's INTERNAL.
        .codec_path("crate::server::codec::ProtoCodec")
        .compile_protos(&[proto], &["proto"])?;
    Ok(())
}
