//! The `acg` binary: the command line lives in src/cli/ (one file per command).

mod cli;

fn main() -> std::process::ExitCode {
    cli::main()
}
