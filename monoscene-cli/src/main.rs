//! The `monoscene` command line: train, eval, predict, convert, preprocess, export, demo.

fn main() -> anyhow::Result<()> {
    anyhow::bail!("monoscene: no subcommands yet")
}
