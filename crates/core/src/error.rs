//! Typed errors. Every variant that concerns a file carries its path, and where it
//! applies the record or byte offset, so a batch log says exactly what broke.

use std::path::PathBuf;

/// Everything that can go wrong in a run.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A parameter is out of range (caught before any I/O).
    #[error("{0}")]
    Config(String),
    /// The input file is malformed or unsupported.
    #[error("{}: {msg}", path.display())]
    BadInput {
        /// The file.
        path: PathBuf,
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
    /// Shorthand for [`Error::BadInput`].
    pub fn bad(path: impl Into<PathBuf>, msg: impl Into<String>) -> Error {
        Error::BadInput {
            path: path.into(),
            msg: msg.into(),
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
