//! `docs/cli.md` is the CLI's own help: every command's and subcommand's `--help`, in
//! command order, on one page. This test builds that page from the binary and fails when the
//! committed one differs; `AVAVLA_WRITE_CLI_DOCS=1 cargo test -p avavla --test cli_reference`
//! rewrites it.

use std::path::PathBuf;
use std::process::Command;

fn help(command: &[&str]) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_avavla"))
        .args(command)
        .arg("--help")
        .output()
        .expect("the avavla binary runs");
    assert!(out.status.success(), "avavla {command:?} --help failed");
    String::from_utf8(out.stdout).expect("help is UTF-8")
}

/// The subcommands a help text lists under `Commands:` (clap's layout), `help` left out.
fn subcommands(help: &str) -> Vec<String> {
    help.lines()
        .skip_while(|l| *l != "Commands:")
        .skip(1)
        .take_while(|l| l.starts_with("  "))
        .filter_map(|l| l.split_whitespace().next())
        .filter(|name| *name != "help")
        .map(str::to_string)
        .collect()
}

fn section(page: &mut String, command: &[&str]) {
    let text = help(command);
    let name = std::iter::once("avavla")
        .chain(command.iter().copied())
        .collect::<Vec<_>>()
        .join(" ");
    page.push_str(&format!(
        "## `{name}`\n\n```text\n{}\n```\n\n",
        text.trim_end()
    ));
    for sub in subcommands(&text) {
        let mut path = command.to_vec();
        path.push(&sub);
        section(page, &path);
    }
}

fn page() -> String {
    let mut page = String::from(
        "# CLI reference\n\n\
         Every command's `--help`, generated from the binary by \
         `crates/avavla/tests/cli_reference.rs` (which fails when this page is out of date; \
         `AVAVLA_WRITE_CLI_DOCS=1 cargo test -p avavla --test cli_reference` rewrites it).\n\n",
    );
    section(&mut page, &[]);
    page
}

/// Purpose: the committed CLI reference is the binary's help, command for command.
#[test]
fn docs_cli_md_is_the_binarys_help() {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../docs/cli.md");
    let want = page();
    assert!(want.contains("## `avavla data decode-bench`"), "{want}");
    if std::env::var_os("AVAVLA_WRITE_CLI_DOCS").is_some() {
        std::fs::write(&path, &want).expect("docs/cli.md is writable");
        return;
    }
    let have = std::fs::read_to_string(&path).unwrap_or_default();
    assert!(
        have == want,
        "docs/cli.md is out of date: run `AVAVLA_WRITE_CLI_DOCS=1 cargo test -p avavla --test \
         cli_reference` and commit it"
    );
}
