// Compiles relight.proto with protox (pure Rust), so no system `protoc` is needed.
fn main() {
    println!("cargo:rerun-if-changed=relight.proto");
    let descriptors = protox::compile(["relight.proto"], ["."]).expect("relight.proto compiles");
    tonic_prost_build::configure().compile_fds(descriptors).expect("code generation from relight.proto");
}
