//! The `edgelpr` command-line tool. See `edgelpr --help`.

mod cli;

fn main() {
    if let Err(e) = cli::main() {
        eprintln!("edgelpr: error: {e}");
        std::process::exit(1);
    }
}
