fn main() {
    std::process::exit(relight::cli::main());
}
