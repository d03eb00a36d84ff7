//! The README's shadow-study example runs as written: the commands of its `sh` block (glTF trees
//! exported from presets, described, a stand built from the inventory with the glTF species map,
//! and a three-frame shadow study rendered as one job) are read from README.md and run in order
//! by the `sylva` binary in a copy of `docs/examples/shadow-study/`. Only the render gets smaller
//! overrides (image size, samples, lattice) so the test takes seconds; the three numbered frames
//! must exist, differ from one another (the sun moved) and be PNGs of the overridden size.

use std::path::{Path, PathBuf};
use std::process::Command;

/// The repository's root (this crate lives in `cli/`).
fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("cli/ has a parent")
        .to_path_buf()
}

/// The command lines of the first `sh` block after the README heading that starts with
/// `heading`, comments and blank lines dropped.
fn readme_commands(heading: &str) -> Vec<String> {
    let readme = std::fs::read_to_string(repo_root().join("README.md")).expect("README.md");
    let section = readme
        .split("\n## ")
        .find(|s| s.starts_with(heading))
        .unwrap_or_else(|| panic!("README has no section {heading:?}"));
    let block = section
        .split("```sh\n")
        .nth(1)
        .and_then(|b| b.split("```").next())
        .unwrap_or_else(|| panic!("section {heading:?} has no sh block"));
    block
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
        .map(str::to_string)
        .collect()
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).expect("create the example copy");
    for entry in std::fs::read_dir(from).expect("read the example folder") {
        let entry = entry.expect("example entry");
        let name = entry.file_name();
        let name = name.to_string_lossy();
        // Only the example's inputs; outputs of an earlier run in the checkout stay behind.
        if name.ends_with(".toml") || name.ends_with(".csv") {
            std::fs::copy(entry.path(), to.join(&*name)).expect("copy an example file");
        }
    }
}

#[test]
fn the_readme_shadow_study_runs_as_written_and_renders_three_different_frames() {
    let commands = readme_commands("A shadow study");
    assert!(
        commands.iter().any(|c| c.starts_with("sylva render")),
        "the example renders: {commands:?}"
    );
    let scratch = tempfile::tempdir().expect("scratch dir");
    let mut cwd = scratch.path().to_path_buf();
    for command in &commands {
        let words: Vec<&str> = command.split_whitespace().collect();
        match words[0] {
            // Building the binary: the test runs the one cargo built for it.
            "cargo" => continue,
            "cd" => {
                assert_eq!(words.len(), 2, "cd takes one folder: {command}");
                let example = repo_root().join(words[1]);
                assert!(example.is_dir(), "{command}: no such folder");
                cwd = scratch.path().join("example");
                copy_dir(&example, &cwd);
                continue;
            }
            "sylva" => {}
            other => panic!("the example runs a command this test does not know: {other}"),
        }
        let mut args: Vec<String> = words[1..].iter().map(|w| w.to_string()).collect();
        if args[0] == "render" {
            // Small and fast; everything else as the README has it.
            args.extend(
                [
                    "--width",
                    "96",
                    "--height",
                    "54",
                    "--spp",
                    "1",
                    "--lattice-size",
                    "16",
                    "--no-lb-cache",
                ]
                .map(String::from),
            );
        }
        let out = Command::new(env!("CARGO_BIN_EXE_sylva"))
            .args(&args)
            .current_dir(&cwd)
            .env("RUST_LOG", "warn")
            .output()
            .expect("running sylva");
        assert!(
            out.status.success(),
            "`{command}` failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        if args[0] == "scene" && args.get(1).map(String::as_str) == Some("species") {
            let printed = String::from_utf8_lossy(&out.stdout);
            assert!(
                printed.contains("leaf") && printed.contains("bark"),
                "`{command}` describes the tree's leaf and bark materials: {printed}"
            );
        }
    }
    let frames: Vec<Vec<u8>> = (1..=3)
        .map(|i| {
            let file = cwd.join(format!("study_{i:04}.png"));
            std::fs::read(&file).unwrap_or_else(|e| panic!("{}: {e}", file.display()))
        })
        .collect();
    for (i, bytes) in frames.iter().enumerate() {
        let image = image::load_from_memory(bytes).expect("a frame is a PNG");
        assert_eq!((image.width(), image.height()), (96, 54), "frame {}", i + 1);
    }
    assert_ne!(frames[0], frames[1], "09:00 and 13:30 differ");
    assert_ne!(frames[1], frames[2], "13:30 and 18:00 differ");
    assert!(
        !cwd.join("study_0004.png").exists() && !cwd.join("study.png").exists(),
        "exactly three numbered frames"
    );
}
