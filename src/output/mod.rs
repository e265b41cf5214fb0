//! The result files: `extrinsic.json` (the one result, written atomically with its history), its
//! exports to other tools' formats, and the solver's append-only observation log.

pub mod export;
pub mod extrinsic;
pub mod obslog;
pub mod overlay;

pub use export::{ExportFormat, export};
pub use extrinsic::{
    Extrinsic, ExtrinsicError, Mode, Provenance, Residuals, SCHEMA, WriteOutcome, WritePolicy,
    input_digest, read_extrinsic, write_extrinsic,
};
pub use obslog::{ObsLog, ObsLogError, Record};
