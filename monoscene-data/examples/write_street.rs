//! Writes a synthetic SSCBench-KITTI-360 sequence (for the port's fixture script,
//! `monoscene-data/tools/make_kitti360_fixture.py`):
//! `cargo run --release -p monoscene-data --example write_street -- ROOT SEQUENCE COUNT SEED`.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [root, seq, count, seed] = args.as_slice() else {
        return Err("usage: write_street ROOT SEQUENCE COUNT SEED".into());
    };
    let ids = monoscene_data::synthetic::write_street_sequence(
        std::path::Path::new(root),
        seq,
        count.parse()?,
        seed.parse()?,
    )?;
    println!("wrote {} frames of {seq} under {root}", ids.len());
    Ok(())
}
