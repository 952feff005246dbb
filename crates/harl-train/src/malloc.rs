//! glibc's allocator set up for training.
//!
//! A training step allocates and frees tensors of a few MiB each, dozens of them a step
//! (a CQL critic's activations over 31 actions for 256 states are 8 MiB apiece). Under
//! glibc's defaults a freed block of that size goes back to the kernel (it was mapped
//! on its own, or it leaves more than the trim threshold free at the heap's top), so
//! the next step's tensor of the same size faults in every page afresh: 3.6 million
//! minor faults in 150 CQL steps. With the mmap threshold at its 32 MiB ceiling and
//! the heap never trimmed the blocks stay in the heap and are reused (34 thousand
//! faults, the step 1.7x as fast by `tools/fit_speed.py`; the segmentation model's
//! steps 1.25x; README, "The allocator"). Blocks above 32 MiB (the feature tables) are
//! still mapped and returned one by one; the heap keeps what the busiest step needed.
//!
//! glibc reads these settings only as a process starts (`GLIBC_TUNABLES`), and the
//! workspace forbids unsafe code (`mallopt`), so `harl-train` restarts itself once,
//! first thing, with them added. A `GLIBC_TUNABLES` that already sets any
//! `glibc.malloc.` entry is left as it is, and `HARL_TRAIN_MALLOC=default` leaves
//! glibc's defaults: that is how a user chooses otherwise.

/// The allocator settings harl-train runs with.
pub const TUNABLES: &str =
    "glibc.malloc.mmap_threshold=33554432:glibc.malloc.trim_threshold=4294967295";

/// The environment variable glibc reads them from.
pub const VARIABLE: &str = "GLIBC_TUNABLES";

/// The environment variable that, set to `default`, keeps glibc's own settings.
pub const CHOICE: &str = "HARL_TRAIN_MALLOC";

/// The `GLIBC_TUNABLES` to restart with, given the present one: [`TUNABLES`] after
/// whatever else it sets; `None` when it already chooses the allocator's settings.
pub fn tunables(present: Option<&str>) -> Option<String> {
    match present.map(str::trim) {
        None | Some("") => Some(TUNABLES.to_string()),
        Some(p) if p.split(':').any(|t| t.starts_with("glibc.malloc.")) => None,
        Some(p) => Some(format!("{p}:{TUNABLES}")),
    }
}

/// On glibc Linux, replaces this process with itself under [`tunables`] (same id,
/// arguments and descriptors) unless they are in force or [`CHOICE`] is `default`;
/// returns, leaving glibc's defaults, where that is not needed or not possible.
pub fn restart_tuned() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        use std::os::unix::process::CommandExt;
        if std::env::var_os(CHOICE).is_some_and(|c| c == "default") {
            return;
        }
        let present = std::env::var(VARIABLE).ok();
        let Some(value) = tunables(present.as_deref()) else {
            return;
        };
        let Ok(exe) = std::env::current_exe() else {
            return;
        };
        let mut args = std::env::args_os();
        let mut command = std::process::Command::new(exe);
        if let Some(arg0) = args.next() {
            command.arg0(arg0);
        }
        // exec returns only when it failed; the run goes on untuned.
        let error = command.args(args).env(VARIABLE, value).exec();
        eprintln!(
            "harl-train: note: running with glibc's allocator defaults (restarting with {VARIABLE} failed: {error})"
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tunables_are_added_once_and_a_users_malloc_choice_is_kept() {
        assert_eq!(tunables(None).as_deref(), Some(TUNABLES));
        assert_eq!(tunables(Some(" ")).as_deref(), Some(TUNABLES));
        assert_eq!(
            tunables(Some("glibc.cpu.hwcaps=-AVX512F")),
            Some(format!("glibc.cpu.hwcaps=-AVX512F:{TUNABLES}"))
        );
        // After the restart, and when the user set an allocator entry of their own.
        assert_eq!(tunables(Some(TUNABLES)), None);
        assert_eq!(
            tunables(Some(
                "glibc.cpu.x86_shstk=off:glibc.malloc.trim_threshold=131072"
            )),
            None
        );
    }
}
