//! Helpers shared by the cross-crate tests in `tests/it.rs`.

/// Path of a workspace binary built next to the test executable.
pub fn workspace_binary(name: &str) -> std::path::PathBuf {
    let mut path = std::env::current_exe().expect("test executable path");
    path.pop();
    if path.ends_with("deps") {
        path.pop();
    }
    path.join(name)
}
