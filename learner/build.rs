//! Build script: libtorch rpath for this package's binaries and tests, and
//! the git commit the binaries are built from (`BIMRL_BUILD_COMMIT`), which
//! every run records in its run dir so that results name the code that made
//! them.

include!("../common/build_rpath.rs");

fn main() {
    emit_libtorch_rpath();
    emit_build_commit();
}

/// `git` in this package's folder; `None` when git or the repository is
/// missing (a source tarball), so that the build never fails for it.
fn git(args: &[&str]) -> Option<String> {
    let out = std::process::Command::new("git")
        .args(args)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_owned())
}

fn emit_build_commit() {
    println!("cargo:rerun-if-env-changed=BIMRL_BUILD_COMMIT");
    let commit = match std::env::var("BIMRL_BUILD_COMMIT") {
        Ok(c) if !c.trim().is_empty() => c.trim().to_owned(),
        _ => head_commit().unwrap_or_else(|| "unknown".to_owned()),
    };
    println!("cargo:rustc-env=BIMRL_BUILD_COMMIT={commit}");
}

/// The workspace paths whose code goes into the learner binary (`configs`:
/// the default and variant configs are compiled in).
const CODE: [&str; 7] = [
    "learner",
    "common",
    "configs",
    "minigrid",
    "proto",
    "Cargo.toml",
    "Cargo.lock",
];

/// HEAD's short hash, `-dirty` when the code in `CODE` differs from it
/// (result files a study rewrites do not count). The script reruns when
/// HEAD moves or that code changes, so the mark follows unstaged edits too.
fn head_commit() -> Option<String> {
    let hash = git(&["rev-parse", "--short=12", "HEAD"])?;
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let git_dir = git(&["rev-parse", "--absolute-git-dir"]).map(std::path::PathBuf::from);
    let head_ref = git(&["symbolic-ref", "-q", "HEAD"]);
    let watched = git_dir
        .iter()
        .flat_map(|dir| {
            ["HEAD", "packed-refs"]
                .into_iter()
                .chain(head_ref.as_deref())
                .map(|f| dir.join(f))
        })
        .chain(CODE.iter().map(|p| root.join(p)));
    // A missing path would make cargo rerun the script on every build.
    for path in watched.filter(|p| p.exists()) {
        println!("cargo:rerun-if-changed={}", path.display());
    }
    let mut status = vec!["status", "--porcelain", "--untracked-files=no", "--"];
    let specs: Vec<String> = CODE.iter().map(|p| format!(":/{p}")).collect();
    status.extend(specs.iter().map(String::as_str));
    let dirty = git(&status).is_some_and(|s| !s.is_empty());
    Some(if dirty { format!("{hash}-dirty") } else { hash })
}
