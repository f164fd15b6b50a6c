//! Code generated from `proto/sensloc/v1/localization.proto` by build.rs.

#[allow(clippy::all, missing_docs)]
pub mod v1 {
    tonic::include_proto!("sensloc.v1");
}

/// The encoded `FileDescriptorSet`, served by gRPC reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("sensloc_descriptor");

/// Fully qualified service name, as health checks and reflection know it.
pub const SERVICE_NAME: &str = "sensloc.v1.Localization";
