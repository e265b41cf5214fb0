//! The solver's append-only observation log: every accepted (and every quarantined) observation is
//! appended and fsynced before it is acknowledged, so a killed solver restarts with all of them.
//!
//! # File format (version 3), all integers little-endian
//!
//! ```text
//! header   8 bytes  magic "PCOBSLOG"
//!          4 bytes  version (u32) = 3 (2: observations without the within-hold lag-one
//!                   statistic, still read: it is optional in the JSON; 1: observations without
//!                   the within-hold scatter, refused)
//!          4 bytes  CRC-32C of the 12 bytes above
//! record   4 bytes  payload length n (u32), at most MAX_RECORD_BYTES
//!          1 byte   kind: 1 = accepted observation, 2 = quarantined observation
//!          4 bytes  CRC-32C of the 5 bytes above (so a damaged length is never trusted)
//!          n bytes  payload: JSON (accepted: an `Observation`; quarantined: `{observation, reason}`)
//!          4 bytes  CRC-32C of the payload
//! ```
//! JSON keeps the records readable with standard tools and exact (serde_json's `float_roundtrip`);
//! at a few observations a minute its size and speed do not matter.
//!
//! # Recovery on open
//!
//! Records are read in order. A record that is cut short by the end of the file, or whose bytes
//! from its start to the end of the file fail their checksum (the tail a crash mid-append leaves,
//! including a tail of zeros some file systems leave after a crash), is a **torn tail**: it is
//! truncated away with a warning and the valid prefix kept. It can only be the last, unacknowledged
//! append, since every acknowledged one was fsynced.
//!
//! A record that fails its checksum **with further bytes after it**, a record header that fails its
//! checksum with anything but zeros after it, or a record intact by its checksum that does not
//! decode, is **corruption** (media or external damage, not a crash). Opening then stops with
//! [`ObsLogError::Corrupt`], naming the file, the offset and what was expected, and leaves the file
//! untouched: after a damaged record the following lengths cannot be trusted, so skipping would be
//! guessing, and truncating would destroy acknowledged data. An operator can move the file aside
//! (the solver then starts a new log) or salvage it with [`ObsLog::scan`], which reports the valid
//! prefix without modifying anything.
//!
//! The one case the format cannot tell apart: media damage inside the payload of the *last* record
//! looks like an interrupted append and is truncated (with a warning naming the offset).

use crate::solve::Observation;
use crc::{CRC_32_ISCSI, Crc};
use serde::{Deserialize, Serialize};
use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

const MAGIC: &[u8; 8] = b"PCOBSLOG";
/// The format version this code writes (and reads, with [`OLDEST_READ_VERSION`]).
/// 2: the observation gained `camera_scatter` and `lidar_scatter`; a version-1 log is refused
/// (its observations cannot say how much the board shook within each hold).
/// 3: the scatter gained `lag_one` (optional: a version-2 log's observations read without it,
/// and the solver keeps its bound for them; records appended to a version-2 log are version-3
/// JSON under the version-2 header, which a version-2 reader reads too, unknown fields being
/// ignored).
pub const VERSION: u32 = 3;
/// The oldest format version read.
pub const OLDEST_READ_VERSION: u32 = 2;
const FILE_HEADER_BYTES: usize = 16;
const RECORD_HEADER_BYTES: usize = 9;
const RECORD_CRC_BYTES: usize = 4;
/// Largest payload accepted, bytes: an observation with a few thousand LiDAR points is ~1 MB of
/// JSON; anything beyond this is a damaged length, not data.
pub const MAX_RECORD_BYTES: u32 = 64 << 20;

const KIND_ACCEPTED: u8 = 1;
const KIND_QUARANTINED: u8 = 2;

/// CRC-32C (Castagnoli, the "iSCSI" polynomial): better error detection than CRC-32/ISO-HDLC for
/// these lengths, and the checksum ext4/btrfs and most log formats use.
const CRC32C: Crc<u32> = Crc::<u32>::new(&CRC_32_ISCSI);

/// How long [`ObsLog::open`] waits for another holder's lock before reporting
/// [`ObsLogError::Locked`]. A lock can outlive its holder's `close` for a moment: a thread of the
/// same process forking a child (the supervisor, a test harness) hands the child a copy of every
/// open descriptor, and the lock goes only when the child execs. A second solver holds it for good.
const LOCK_WAIT_S: f64 = 1.0;
/// Pause between two attempts to take the lock.
const LOCK_RETRY_S: f64 = 0.02;

/// One record of the log.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Record {
    /// An observation the solver accepted.
    Accepted(Observation),
    /// An observation the solver quarantined, with its reason (shown by `planecal status`).
    Quarantined {
        /// The observation.
        observation: Observation,
        /// Why it was quarantined.
        reason: String,
    },
}

#[derive(Serialize, Deserialize)]
struct QuarantinedPayload {
    observation: Observation,
    reason: String,
}

/// Errors of the observation log.
#[derive(Debug, thiserror::Error)]
pub enum ObsLogError {
    /// The OS refused an operation.
    #[error("{path}: {op}: {error}")]
    Io {
        /// The log file.
        path: PathBuf,
        /// What was being done.
        op: &'static str,
        /// The OS error (in the message, not chained, so `{:#}` chains do not print it twice).
        error: std::io::Error,
    },
    /// The file is not an observation log (wrong magic).
    #[error(
        "{path}: not a planecal observation log (expected magic \"PCOBSLOG\", found {found:?})"
    )]
    NotALog {
        /// The file.
        path: PathBuf,
        /// The first bytes found.
        found: Vec<u8>,
    },
    /// The log was written by a different format version.
    #[error(
        "{path}: observation log version {found}, this build reads versions {OLDEST_READ_VERSION}..={VERSION} only (move the file aside: the solver then starts a new log)"
    )]
    UnsupportedVersion {
        /// The file.
        path: PathBuf,
        /// The version in the file.
        found: u32,
    },
    /// A record in the middle of the file is damaged (module docs: the file is left untouched).
    #[error(
        "{path}: corrupt record at byte offset {offset}: {expected}; {valid_records} records before it are intact; the file was left untouched"
    )]
    Corrupt {
        /// The file.
        path: PathBuf,
        /// Byte offset of the damaged record's start.
        offset: u64,
        /// What was expected there.
        expected: String,
        /// Records before it that are intact.
        valid_records: usize,
    },
    /// Another process (another solver) has the log open.
    #[error("{path}: the observation log is in use by another process")]
    Locked {
        /// The file.
        path: PathBuf,
    },
    /// A record to append could not be encoded (non-finite numbers have no JSON form).
    #[error("{path}: cannot encode the record: {error}")]
    Encode {
        /// The file.
        path: PathBuf,
        /// The serializer's message (in the message, not chained).
        error: serde_json::Error,
    },
    /// A record to append is larger than [`MAX_RECORD_BYTES`].
    #[error("{path}: record of {len} bytes exceeds the limit of {MAX_RECORD_BYTES} bytes")]
    TooLarge {
        /// The file.
        path: PathBuf,
        /// The encoded length.
        len: usize,
    },
}

/// What [`ObsLog::scan`] found in a log's bytes.
#[derive(Debug, Clone, PartialEq)]
pub struct Scan {
    /// The intact records, in order.
    pub records: Vec<Record>,
    /// Length of the intact prefix (header plus intact records), bytes.
    pub valid_len: u64,
    /// What ended the scan.
    pub end: ScanEnd,
}

/// How a scan ended.
#[derive(Debug, Clone, PartialEq)]
pub enum ScanEnd {
    /// At the end of the file, exactly after a record (or the header).
    Clean,
    /// A torn tail starting at `valid_len` (module docs).
    TornTail {
        /// Why it is torn.
        what: String,
    },
    /// Corruption at `valid_len` with more bytes after it.
    Corrupt {
        /// What was expected.
        expected: String,
    },
}

/// An open observation log, positioned for appending.
#[derive(Debug)]
pub struct ObsLog {
    path: PathBuf,
    file: File,
    len: u64,
}

impl ObsLog {
    /// Opens (creating if absent) the log at `path`, recovering a torn tail, and returns it with
    /// every intact record.
    pub fn open(path: &Path) -> Result<(Self, Vec<Record>), ObsLogError> {
        let io = |op: &'static str| {
            let path = path.to_path_buf();
            move |error| ObsLogError::Io { path, op, error }
        };
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(path)
            .map_err(io("opening"))?;
        // One writer per log: a second solver appending to the same file would interleave
        // records. The advisory lock (flock) is released when the file is closed or the process
        // dies, so a SIGKILLed solver never leaves it held.
        let lock_deadline =
            std::time::Instant::now() + std::time::Duration::from_secs_f64(LOCK_WAIT_S);
        loop {
            match file.try_lock() {
                Ok(()) => break,
                Err(std::fs::TryLockError::WouldBlock)
                    if std::time::Instant::now() < lock_deadline =>
                {
                    std::thread::sleep(std::time::Duration::from_secs_f64(LOCK_RETRY_S));
                }
                Err(std::fs::TryLockError::WouldBlock) => {
                    return Err(ObsLogError::Locked {
                        path: path.to_path_buf(),
                    });
                }
                Err(std::fs::TryLockError::Error(error)) => {
                    return Err(ObsLogError::Io {
                        path: path.to_path_buf(),
                        op: "locking",
                        error,
                    });
                }
            }
        }
        let mut bytes = Vec::new();
        file.read_to_end(&mut bytes).map_err(io("reading"))?;

        if bytes.len() < FILE_HEADER_BYTES {
            // Empty, or a crash while the header was being written: start afresh, but only if what
            // is there is a prefix of our own header (never clobber some other file).
            let header = file_header();
            if header.get(..bytes.len()) != Some(bytes.as_slice()) {
                return Err(ObsLogError::NotALog {
                    path: path.to_path_buf(),
                    found: bytes,
                });
            }
            if !bytes.is_empty() {
                tracing::warn!(path = %path.display(), len = bytes.len(), "torn log header; rewriting it");
            }
            file.set_len(0).map_err(io("truncating a torn header"))?;
            file.seek(SeekFrom::Start(0)).map_err(io("seeking"))?;
            file.write_all(&header).map_err(io("writing the header"))?;
            file.sync_all().map_err(io("syncing"))?;
            sync_parent(path)?;
            return Ok((
                Self {
                    path: path.to_path_buf(),
                    file,
                    len: FILE_HEADER_BYTES as u64,
                },
                Vec::new(),
            ));
        }

        let scan = Self::scan(&bytes, path)?;
        match &scan.end {
            ScanEnd::Clean => {}
            ScanEnd::TornTail { what } => {
                tracing::warn!(
                    path = %path.display(),
                    offset = scan.valid_len,
                    dropped_bytes = bytes.len() as u64 - scan.valid_len,
                    what = %what,
                    "torn tail in the observation log (an append interrupted by a crash); truncating it"
                );
                file.set_len(scan.valid_len)
                    .map_err(io("truncating the torn tail"))?;
                file.sync_all().map_err(io("syncing"))?;
            }
            ScanEnd::Corrupt { expected } => {
                return Err(ObsLogError::Corrupt {
                    path: path.to_path_buf(),
                    offset: scan.valid_len,
                    expected: expected.clone(),
                    valid_records: scan.records.len(),
                });
            }
        }
        file.seek(SeekFrom::Start(scan.valid_len))
            .map_err(io("seeking"))?;
        Ok((
            Self {
                path: path.to_path_buf(),
                file,
                len: scan.valid_len,
            },
            scan.records,
        ))
    }

    /// Reads a log's bytes without changing anything: the intact records and how the scan ended.
    /// Errors only when the file header itself is wrong (`path` names the file in errors).
    pub fn scan(bytes: &[u8], path: &Path) -> Result<Scan, ObsLogError> {
        let header = bytes.get(..FILE_HEADER_BYTES).unwrap_or(bytes);
        if header.get(..8) != Some(MAGIC.as_slice()) {
            return Err(ObsLogError::NotALog {
                path: path.to_path_buf(),
                found: header.get(..8).unwrap_or(header).to_vec(),
            });
        }
        if header.len() < FILE_HEADER_BYTES {
            return Ok(Scan {
                records: Vec::new(),
                valid_len: 0,
                end: ScanEnd::TornTail {
                    what: "file header cut short".into(),
                },
            });
        }
        let version = u32_at(header, 8).unwrap_or(0);
        if u32_at(header, 12) != Some(CRC32C.checksum(header.get(..12).unwrap_or(&[]))) {
            return Err(ObsLogError::NotALog {
                path: path.to_path_buf(),
                found: header.to_vec(),
            });
        }
        if !(OLDEST_READ_VERSION..=VERSION).contains(&version) {
            return Err(ObsLogError::UnsupportedVersion {
                path: path.to_path_buf(),
                found: version,
            });
        }

        let mut records = Vec::new();
        let mut pos = FILE_HEADER_BYTES;
        let end = loop {
            let rest = bytes.get(pos..).unwrap_or(&[]);
            if rest.is_empty() {
                break ScanEnd::Clean;
            }
            match parse_record(rest) {
                Parsed::Record(r, used) => {
                    records.push(*r);
                    pos += used;
                }
                Parsed::Torn(what) => break ScanEnd::TornTail { what },
                Parsed::Undecodable(expected) => break ScanEnd::Corrupt { expected },
                Parsed::Bad { expected, used } => {
                    // The damaged bytes reach the end of the file: an interrupted last append.
                    // A zeroed tail (the file system extended the file but the data never landed)
                    // is the same case.
                    // A damaged record header (extent unknown) is torn only if all that follows
                    // is zeros; otherwise later records may be intact and must not be cut away.
                    let at_end = used.is_some_and(|u| u >= rest.len());
                    if at_end || rest.iter().all(|&b| b == 0) {
                        break ScanEnd::TornTail { what: expected };
                    }
                    break ScanEnd::Corrupt { expected };
                }
            }
        };
        Ok(Scan {
            records,
            valid_len: pos as u64,
            end,
        })
    }

    /// Appends one record and fsyncs it; when this returns `Ok`, the record survives a crash.
    pub fn append(&mut self, record: &Record) -> Result<(), ObsLogError> {
        let encoded = match record {
            Record::Accepted(o) => serde_json::to_vec(o).map(|p| (KIND_ACCEPTED, p)),
            Record::Quarantined {
                observation,
                reason,
            } => serde_json::to_vec(&QuarantinedPayload {
                observation: observation.clone(),
                reason: reason.clone(),
            })
            .map(|p| (KIND_QUARANTINED, p)),
        };
        let (kind, payload) = encoded.map_err(|error| ObsLogError::Encode {
            path: self.path.clone(),
            error,
        })?;
        let len = u32::try_from(payload.len())
            .ok()
            .filter(|&l| l <= MAX_RECORD_BYTES)
            .ok_or_else(|| ObsLogError::TooLarge {
                path: self.path.clone(),
                len: payload.len(),
            })?;
        let mut buf = Vec::with_capacity(RECORD_HEADER_BYTES + payload.len() + RECORD_CRC_BYTES);
        buf.extend_from_slice(&len.to_le_bytes());
        buf.push(kind);
        let hcrc = CRC32C.checksum(&buf);
        buf.extend_from_slice(&hcrc.to_le_bytes());
        buf.extend_from_slice(&payload);
        buf.extend_from_slice(&CRC32C.checksum(&payload).to_le_bytes());

        let io = |op: &'static str| {
            let path = self.path.clone();
            move |error| ObsLogError::Io { path, op, error }
        };
        // One write of the whole record at the known end; on failure cut back to the last intact
        // record so a later append does not land after garbage.
        let res = self
            .file
            .seek(SeekFrom::Start(self.len))
            .and_then(|_| self.file.write_all(&buf))
            .and_then(|()| self.file.sync_data());
        if let Err(e) = res {
            let _ = self.file.set_len(self.len);
            return Err(io("appending")(e));
        }
        self.len += buf.len() as u64;
        Ok(())
    }

    /// The log's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Current length of the log, bytes.
    pub fn len_bytes(&self) -> u64 {
        self.len
    }
}

fn file_header() -> [u8; FILE_HEADER_BYTES] {
    let mut h = [0u8; FILE_HEADER_BYTES];
    let (magic, rest) = h.split_at_mut(8);
    magic.copy_from_slice(MAGIC);
    let (ver, crc) = rest.split_at_mut(4);
    ver.copy_from_slice(&VERSION.to_le_bytes());
    let mut first = [0u8; 12];
    let (m, v) = first.split_at_mut(8);
    m.copy_from_slice(MAGIC);
    v.copy_from_slice(&VERSION.to_le_bytes());
    crc.copy_from_slice(&CRC32C.checksum(&first).to_le_bytes());
    h
}

fn u32_at(b: &[u8], at: usize) -> Option<u32> {
    let s = b.get(at..at.checked_add(4)?)?;
    Some(u32::from_le_bytes(s.try_into().ok()?))
}

enum Parsed {
    /// A record and the bytes it used.
    Record(Box<Record>, usize),
    /// Cut short by the end of the data.
    Torn(String),
    /// Intact by its checksum but not a record this build understands: never a torn tail.
    Undecodable(String),
    /// Damaged; `used` is the record's extent if its header could be trusted.
    Bad {
        expected: String,
        used: Option<usize>,
    },
}

fn parse_record(b: &[u8]) -> Parsed {
    let Some(head) = b.get(..RECORD_HEADER_BYTES) else {
        return Parsed::Torn(format!(
            "record header cut short ({} of {RECORD_HEADER_BYTES} bytes)",
            b.len()
        ));
    };
    let (len_kind, hcrc) = head.split_at(5);
    if u32_at(hcrc, 0) != Some(CRC32C.checksum(len_kind)) {
        return Parsed::Bad {
            expected: "a record header whose CRC-32C matches".into(),
            used: None,
        };
    }
    let len = u32_at(len_kind, 0).unwrap_or(u32::MAX);
    let kind = len_kind.get(4).copied().unwrap_or(0);
    let used = RECORD_HEADER_BYTES + len as usize + RECORD_CRC_BYTES;
    if len > MAX_RECORD_BYTES || !matches!(kind, KIND_ACCEPTED | KIND_QUARANTINED) {
        return Parsed::Bad {
            expected: format!(
                "a record kind 1 or 2 with length ≤ {MAX_RECORD_BYTES} (found kind {kind}, length {len})"
            ),
            used: None,
        };
    }
    let Some(body) = b.get(RECORD_HEADER_BYTES..used) else {
        return Parsed::Torn(format!(
            "record of {used} bytes cut short at {} bytes",
            b.len()
        ));
    };
    let (payload, crc) = body.split_at(len as usize);
    if u32_at(crc, 0) != Some(CRC32C.checksum(payload)) {
        return Parsed::Bad {
            expected: format!("a payload of {len} bytes whose CRC-32C matches"),
            used: Some(used),
        };
    }
    let record = if kind == KIND_ACCEPTED {
        serde_json::from_slice::<Observation>(payload).map(Record::Accepted)
    } else {
        serde_json::from_slice::<QuarantinedPayload>(payload).map(|q| Record::Quarantined {
            observation: q.observation,
            reason: q.reason,
        })
    };
    match record {
        Ok(r) => Parsed::Record(Box::new(r), used),
        // The checksum matched, so these are the bytes that were written: a format mismatch,
        // never a crash artefact.
        Err(e) => Parsed::Undecodable(format!(
            "a JSON observation (the checksum matches, so these bytes were written so: {e})"
        )),
    }
}

fn sync_parent(path: &Path) -> Result<(), ObsLogError> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(|error| ObsLogError::Io {
            path: dir.to_path_buf(),
            op: "syncing the directory",
            error,
        })
}
