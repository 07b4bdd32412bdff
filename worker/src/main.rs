fn main() {
    std::process::exit(relight_worker::main());
}
