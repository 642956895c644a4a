//! Writes synthetic NYUv2 rooms (for the benchmarks, e.g. `benches/dist_step.sh`):
//! `cargo run --release -p monoscene-data --example write_rooms -- ROOT SPLIT COUNT SEED`.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [root, split, count, seed] = args.as_slice() else {
        return Err("usage: write_rooms ROOT SPLIT COUNT SEED".into());
    };
    let paths = monoscene_data::synthetic::write_split(
        std::path::Path::new(root),
        split,
        count.parse()?,
        seed.parse()?,
    )?;
    println!("wrote {} rooms into {root}/NYU{split}", paths.len());
    Ok(())
}
