fn main() {
    std::process::exit(relight_coordinator::cli::main());
}
