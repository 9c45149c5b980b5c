//! Typed errors. Every variant that concerns a file carries its path, and where it
//! applies the record or byte offset, so a batch log says exactly what broke.

use std::path::PathBuf;

/// Everything that can go wrong in a run.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A parameter is out of range (caught before any I/O).
    #[error("{0}")]
    Config(String),
    /// The input file cannot be read as a point cloud: what kind of fault, and where.
    #[error("{}: {msg}", path.display())]
    BadInput {
        /// The file.
        path: PathBuf,
        /// The kind of fault, for callers that act on it (skip an unsupported tile,
        /// fetch a truncated one again).
        fault: Fault,
        /// What is wrong, with the record or offset where it applies.
        msg: String,
    },
    /// An I/O failure on a file (reading, writing, disk full).
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The operating system's error.
        source: std::io::Error,
    },
    /// The run was interrupted (SIGINT/SIGTERM); temporary files were removed.
    #[error("interrupted")]
    Interrupted,
    /// A broken invariant inside pointsieve (a bug: please report it).
    #[error("internal error: {0}")]
    Internal(String),
    /// Some points of a run over part of a cloud depend on points it did not load
    /// (never raised when the whole cloud is loaded).
    #[error("{0}")]
    Shard(ShardStop),
    /// A callback the caller gave the run (a sharded run's reduction) stopped it; the
    /// reason is the caller's own type, which the caller recognises by downcasting.
    #[error("{0}")]
    Stopped(Box<dyn std::error::Error + Send + Sync>),
}

/// The kind of fault in an input file, whatever its format. The message says the rest.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum Fault {
    /// It cannot be opened or read: missing, no permission, a folder, a pipe or device
    /// where a file is needed.
    Unreadable,
    /// It is not a file of the format its name or signature claims (empty, wrong
    /// signature, unknown extension).
    NotFormat,
    /// It ends before what its own header declares (a cut-off copy or download).
    Truncated,
    /// It is valid but uses what pointsieve does not read: a format version, a point
    /// format, a compressor, a property type.
    Unsupported,
    /// It contradicts its format or itself: offsets, counts, sizes, scales or values
    /// that cannot hold.
    Malformed,
}

/// Why a run over part of a cloud (the engine with a `ShardView`) stopped before the
/// end of its pass.
#[derive(Debug, Clone, PartialEq)]
pub enum ShardStop {
    /// Some core points depend on points beyond the loaded halo: reload wider.
    Uncertified {
        /// How many core points.
        points: u64,
        /// How much wider the loaded box must be for all of them: their k-th distance
        /// in the loaded points (an upper bound of the true one) beyond their clearance.
        need: f64,
        /// Each such point's local id (its index among the loaded points) and that
        /// k-th distance, when the values are per point (SOR): loading every point
        /// within it of that point certifies it. Empty for values over the graph.
        reach: Vec<(u32, f64)>,
    },
}

impl std::fmt::Display for ShardStop {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ShardStop::Uncertified { points, .. } => {
                write!(f, "{points} core points reach beyond the halo")
            }
        }
    }
}

impl Error {
    /// Shorthand for [`Error::BadInput`] of a malformed file.
    pub fn bad(path: impl Into<PathBuf>, msg: impl Into<String>) -> Error {
        Error::bad_as(path, Fault::Malformed, msg)
    }

    /// Shorthand for [`Error::BadInput`] with its kind of fault.
    pub fn bad_as(path: impl Into<PathBuf>, fault: Fault, msg: impl Into<String>) -> Error {
        Error::BadInput {
            path: path.into(),
            fault,
            msg: msg.into(),
        }
    }

    /// The kind of fault when the error is a bad input file.
    pub fn fault(&self) -> Option<Fault> {
        match self {
            Error::BadInput { fault, .. } => Some(*fault),
            _ => None,
        }
    }

    /// Shorthand for [`Error::Io`].
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Error {
        Error::Io {
            path: path.into(),
            source,
        }
    }
}

/// Result alias.
pub type Result<T> = std::result::Result<T, Error>;
