//! Prints the camera conversion benchmark (what `planecal bench camera` will call):
//! `cargo run --release -p camera --example bench_convert [repeats]`.

// An example is a command-line tool: printing is its output.
#![allow(clippy::print_stdout)]

fn main() -> Result<(), camera::bench::BenchError> {
    let repeats = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(20);
    let rows = camera::bench::bench_conversions(repeats)?;
    print!("{}", camera::bench::format_table(&rows));
    Ok(())
}
