//! Layout generators, one file per env family. Each reproduces its Python
//! `_gen_grid` draw for draw (minigrid-spec.md §5): the same calls to
//! `integers`, in the same order, with the same spans.

pub mod door_key;
pub mod empty;
pub mod key_corridor;
pub mod multi_room;
pub mod spec_zoo;
