fn main() -> std::process::ExitCode {
    gelstereo_cli::main()
}
mod gelstereo_cli {
    pub fn main() -> std::process::ExitCode {
        std::process::ExitCode::SUCCESS
    }
}
