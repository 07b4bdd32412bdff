// Compiles relight.proto with protox (pure Rust), so no system `protoc` is needed.
fn main() {
    println!("cargo:rerun-if-changed=relight.proto");
    let descriptors = protox::compile(["relight.proto"], ["."]).expect("relight.proto compiles");
    // A result's encoded values stay in the received buffer (`Bytes`), not copied out of it.
    tonic_prost_build::configure()
        .bytes(".relight.v1.ResultChunk.encoded")
        .compile_fds(descriptors)
        .expect("code generation from relight.proto");
}
