//! Presets of the sections whose defaults depend on the machine: `[tdmpc]` and `[loop]` each
//! start from `"cpu"` (the default, sized for a 2-core machine) or `"paper"` (the official
//! settings), and the fields a config writes override the preset's values.

use std::cell::Cell;

use serde::{Deserialize, Serialize};

/// The starting point of a section with presets.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// Sized for a 2-core machine.
    #[default]
    Cpu,
    /// The paper's official settings.
    Paper,
}

/// The preset of every section that has one.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub(crate) struct Presets {
    /// `[tdmpc] preset`.
    pub(crate) tdmpc: Preset,
    /// `[loop] preset`.
    pub(crate) loop_sac: Preset,
}

impl Presets {
    /// The presets a config text names (`cpu` where it names none or an unknown one: the
    /// deserialisation that follows reports that with its position).
    pub(crate) fn of(text: &str) -> Self {
        let table = toml::from_str::<toml::Table>(text).ok();
        let read = |section: &str| {
            table
                .as_ref()
                .and_then(|t| t.get(section)?.get("preset")?.as_str().map(str::to_owned))
                .and_then(|p| Preset::deserialize(toml::Value::String(p)).ok())
                .unwrap_or_default()
        };
        Self {
            tdmpc: read("tdmpc"),
            loop_sac: read("loop"),
        }
    }
}

thread_local! {
    /// The presets whose values fill the fields a config does not write: serde's container
    /// default takes no argument, so the parser sets this around the one deserialisation that
    /// reads it.
    static DEFAULTS: Cell<Presets> = const {
        Cell::new(Presets { tdmpc: Preset::Cpu, loop_sac: Preset::Cpu })
    };
}

/// The presets in force (see [`with_defaults`]).
pub(crate) fn defaults() -> Presets {
    DEFAULTS.get()
}

/// Runs `f` (a deserialisation of a run config) with `presets` as the sections' defaults.
pub(crate) fn with_defaults<R>(presets: Presets, f: impl FnOnce() -> R) -> R {
    let before = DEFAULTS.replace(presets);
    let out = f();
    DEFAULTS.set(before);
    out
}
