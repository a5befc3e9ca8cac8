fn main() -> std::process::ExitCode {
    gelstereo::cli::main()
}
