//! The names of the files pointsieve makes beside its outputs and in scratch and shared
//! folders: made here and parsed here, so the cleanup of a killed run's leftovers
//! (`stale`) recognises every one of them. Each is hidden (a leading dot) and carries
//! [`MARK`]; those that belong to one process carry its PID.

/// What every name pointsieve makes for itself contains.
pub const MARK: &str = ".pointsieve-";
/// The prefix of a run's scratch folder.
const SCRATCH: &str = ".pointsieve-scratch-";

/// `.NAME.pointsieve-PID.tmp`: a file this process is writing (an output before its
/// rename, a probe, a shard step's scratch).
pub fn temp_name(name: &str) -> String {
    format!(".{name}{MARK}{}.tmp", std::process::id())
}

/// `.pointsieve-scratch-PID`, or `.pointsieve-scratch-PID.N` for the `n`-th later run
/// of the same process (a library caller's).
pub fn scratch_name(n: usize) -> String {
    match n {
        0 => format!("{SCRATCH}{}", std::process::id()),
        n => format!("{SCRATCH}{}.{n}", std::process::id()),
    }
}

/// `.WHAT.pointsieve-lock.tmp`: a lock file shared by the processes of a sharded run
/// (no PID: any of them may hold it).
pub fn lock_name(what: &str) -> String {
    format!(".{what}{MARK}lock.tmp")
}

/// Whether a name is one of the temporary files above (outputs being written, probes,
/// locks, scratch of a shard step).
pub fn is_temp(name: &str) -> bool {
    name.starts_with('.') && name.ends_with(".tmp") && name.contains(MARK)
}

/// Whether a name is a scratch folder's.
pub fn is_scratch(name: &str) -> bool {
    name.starts_with(SCRATCH)
}

/// The PID in the name of a scratch folder or a temporary file, if the name is one of
/// ours and carries one.
pub fn pid_of(name: &str) -> Option<u32> {
    let digits = if let Some(p) = name.strip_prefix(SCRATCH) {
        match p.split_once('.') {
            Some((pid, n)) if !n.is_empty() && n.bytes().all(|b| b.is_ascii_digit()) => pid,
            Some(_) => return None,
            None => p,
        }
    } else {
        let rest = name.strip_prefix('.')?.strip_suffix(".tmp")?;
        let at = rest.rfind(MARK)?;
        &rest[at + MARK.len()..]
    };
    if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    digits.parse().ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_parse() {
        assert_eq!(pid_of(".pointsieve-scratch-123"), Some(123));
        assert_eq!(pid_of(".out.las.pointsieve-45.tmp"), Some(45));
        assert_eq!(pid_of(".a.pointsieve-1.b.pointsieve-7.tmp"), Some(7));
        assert_eq!(pid_of(".pointsieve-scratch-"), None);
        assert_eq!(pid_of(".pointsieve-scratch-123.4"), Some(123));
        assert_eq!(pid_of(".pointsieve-scratch-123.x"), None);
        assert_eq!(pid_of(".pointsieve-scratch-123."), None);
        assert_eq!(pid_of("out.las"), None);
        assert_eq!(pid_of(".out.las.pointsieve-x.tmp"), None);
        assert_eq!(pid_of(&lock_name("merge-sor")), None);
    }

    /// What is made here parses here.
    #[test]
    fn made_names_parse() {
        let me = Some(std::process::id());
        assert_eq!(pid_of(&temp_name("out.las")), me);
        assert_eq!(pid_of(&temp_name("probe")), me);
        assert_eq!(pid_of(&scratch_name(0)), me);
        assert_eq!(pid_of(&scratch_name(3)), me);
        assert!(is_scratch(&scratch_name(2)) && !is_temp(&scratch_name(2)));
        for n in [temp_name("o.ply"), lock_name("merge-end")] {
            assert!(is_temp(&n), "{n}");
        }
        assert!(!is_temp("out.las") && !is_temp(".hidden.tmp"));
    }
}
