//! `docs/api.md`'s "Your own video" block, run as written against the real
//! server: every `#>` line must be what the command before it printed.
//! The block is plain shell (curl, python3); the test skips, saying why,
//! on a machine without them.

use std::process::Command;

mod common;
use common::start;

/// The first ```sh block after the heading `heading` in `doc`.
fn block_after(doc: &str, heading: &str) -> Option<String> {
    let at = doc.find(heading)?;
    let rest = &doc[at..];
    let start = rest.find("```sh\n")? + "```sh\n".len();
    let end = rest[start..].find("```")?;
    Some(rest[start..start + end].to_string())
}

/// The lines a block says its commands print (`#> ` lines), in order.
fn expected_output(block: &str) -> Vec<String> {
    block
        .lines()
        .filter_map(|l| l.trim_start().strip_prefix("#>"))
        .map(|l| l.trim().to_string())
        .collect()
}

fn have(tool: &str) -> bool {
    Command::new(tool)
        .arg("--version")
        .output()
        .is_ok_and(|o| o.status.success())
}

#[test]
fn the_expected_lines_are_read_from_the_block() {
    let block = "a\n#> 1\n  #> two words \n# not output\n";
    assert_eq!(expected_output(block), ["1", "two words"]);
    let doc = "## X\ntext\n```sh\necho hi\n```\n## Y\n```sh\nno\n```\n";
    assert_eq!(block_after(doc, "## X").as_deref(), Some("echo hi\n"));
    assert_eq!(block_after(doc, "## Z"), None);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn your_own_video_runs_as_documented() {
    if !(have("curl") && have("python3") && have("bash")) {
        eprintln!("skipped: docs/api.md's commands need curl, python3 and bash on the PATH");
        return;
    }
    let doc = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/docs/api.md")).unwrap();
    let block = block_after(&doc, "## Your own video").expect("docs/api.md has the block");
    let expected = expected_output(&block);
    assert!(
        expected.len() >= 8,
        "the block shows its output: {expected:?}"
    );
    let s = start(visage::service::Config::default()).await;
    let host = s.base.trim_start_matches("http://").to_string();
    let script = block.replace("localhost:8080", &host);
    let dir = std::env::temp_dir().join(format!("visage-api-doc-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let work = dir.clone();
    let out = tokio::task::spawn_blocking(move || {
        Command::new("bash")
            .args(["-euo", "pipefail", "-c", &script])
            .current_dir(&work)
            .output()
    })
    .await
    .unwrap()
    .unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "the block failed: {}\nstdout:\n{stdout}\nstderr:\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    let printed: Vec<String> = stdout.lines().map(|l| l.trim().to_string()).collect();
    assert_eq!(
        printed, expected,
        "what the block printed (left) and what docs/api.md shows (right)"
    );
}
