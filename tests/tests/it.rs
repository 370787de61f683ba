//! The one integration-test binary of the workspace (every link of libtorch
//! is expensive, so cross-crate tests share it).
//!
//! - `cli`: the thin binaries' command lines.

mod cli {
    use clap::Parser;

    #[test]
    fn actor_and_learner_print_help() {
        for (name, err) in [
            (
                "actor",
                actor::Args::try_parse_from(["actor", "--help"])
                    .map(|_| ())
                    .unwrap_err(),
            ),
            (
                "learner",
                learner::Args::try_parse_from(["learner", "--help"])
                    .map(|_| ())
                    .unwrap_err(),
            ),
        ] {
            assert_eq!(err.kind(), clap::error::ErrorKind::DisplayHelp, "{name}");
            assert!(err.to_string().contains("Usage"), "{name}: {err}");
        }
    }

    #[test]
    fn learner_rejects_an_unknown_env_listing_the_known_ones() {
        let args = learner::Args::try_parse_from(["learner", "--env", "MiniGrid-Bogus-v0"])
            .expect("parses");
        let msg = format!("{:#}", learner::run(args).unwrap_err());
        assert!(
            msg.contains("MiniGrid-Bogus-v0") && msg.contains("MiniGrid-MultiRoom-N4-S5-v1"),
            "{msg}"
        );
    }
}
