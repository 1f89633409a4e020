//! Night logs: one MCAP file per night (DESIGN.md §7 "Night log"; §10 "TIME ... MCAP uses its
//! u64 log time in ns").
//!
//! A night log holds many exposures. Every message is protobuf-encoded, and every channel's
//! schema is embedded in the file (schema encoding `protobuf`, schema data = a serialized
//! `google.protobuf.FileDescriptorSet` holding [`NIGHTLOG_PROTO`], message encoding `protobuf`),
//! so generic MCAP tools (Foxglove, the `mcap` CLI, the PyPI `mcap` + `mcap-protobuf-support`
//! readers) decode it without this crate. The channels:
//!
//! | topic | schema | one message per |
//! |---|---|---|
//! | `/ft/exposure` | `gravity_ft.nightlog.Exposure` | exposure: index, absolute acquisition start (ns), the primary-header keywords (name, typed value, comment), the `IMAGING_DETECTOR_FT` rows, `OI_WAVELENGTH`, `nx`, polarization |
//! | `/ft/frames` | `gravity_ft.nightlog.Frame` | DIT: exposure index, `TIME` (µs since the acquisition start), `PIX` (packed float, the FITS pixel order of §7) |
//! | `/ft/opdc` | `gravity_ft.nightlog.OpdcRow` | OPDC row: exposure index, `TIME`, every column of [`Opdc`] the exposure has (absent columns: scalar unset — proto3 `optional` — or repeated field empty) |
//! | `/ft/events` | `gravity_ft.nightlog.Event` | event: time (ns), kind (`EXPOSURE_START`, `EXPOSURE_END`, `STATE`, …), text, open exposure |
//!
//! Times. The MCAP log time (= publish time) of a frame or OPDC row is
//! `start_ns + 1000·TIME`, with `start_ns` the acquisition start (`ESO PCR ACQ START`) stored in
//! the exposure message; the exposure message and its `EXPOSURE_START` event are logged at
//! `start_ns`, the `EXPOSURE_END` event at the exposure's last message. `start_ns` is whatever
//! clock the caller uses (ns since the Unix epoch, UTC, for real nights).
//!
//! Layout of the file. zstd-compressed chunks of ≈ 1 MiB with message indexes, chunk indexes and
//! statistics in the summary, so readers seek. [`NightLogWriter`] starts a new chunk at every
//! exposure. Messages of an exposure are written between its exposure message and the next one;
//! [`NightLog::open`] uses that to index a night without decoding it: it reads the summary,
//! counts each chunk's frame and OPDC messages from the chunk's message-index record headers,
//! and decompresses only the chunks holding exposure or event messages. Frames are then read
//! chunk by chunk, so memory does not grow with the night; every frame read is checked against
//! its exposure index and the layout's pixel count. Chunks are decompressed whole and their CRC
//! checked before any record is parsed; record lengths are bounded by the chunk size, so a
//! corrupt file is an error, not a panic or a huge allocation. Only zstd (and uncompressed)
//! chunks are read: the `mcap` crate is built without lz4, and an lz4 chunk is an error naming
//! the file and channel (re-compress with `mcap compress`).
//!
//! Writing is atomic (DESIGN.md §7 products): a temporary file next to the target, renamed by
//! [`NightLogWriter::finish`]; an existing file is not replaced without `force`; a writer dropped
//! without `finish` removes its temporary file.

use super::recording::{
    DetectorRegion, DprType, FrameBlock, Header, IoError, KeyValue, Keyword, Layout, Opdc,
    Recording,
};
use crate::instrument::Polarization;
use ::mcap::records::MessageHeader;
use prost::Message as _;
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{BufWriter, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Topic of the frames (one message per DIT).
pub const TOPIC_FRAMES: &str = "/ft/frames";
/// Topic of the OPDC rows (one message per row).
pub const TOPIC_OPDC: &str = "/ft/opdc";
/// Topic of the exposure headers (one message per exposure).
pub const TOPIC_EXPOSURE: &str = "/ft/exposure";
/// Topic of the events.
pub const TOPIC_EVENTS: &str = "/ft/events";

/// Event kind written by [`NightLogWriter::begin_exposure`].
pub const EVENT_EXPOSURE_START: &str = "EXPOSURE_START";
/// Event kind written by [`NightLogWriter::end_exposure`].
pub const EVENT_EXPOSURE_END: &str = "EXPOSURE_END";
/// Event kind for state-machine changes (IDLE/SEARCHING/TRACKING), by convention.
pub const EVENT_STATE: &str = "STATE";

/// Protobuf package of the night-log messages.
pub const PROTO_PACKAGE: &str = "gravity_ft.nightlog";
/// Name of the `.proto` file inside the embedded `FileDescriptorSet`.
pub const PROTO_FILE: &str = "gravity_ft/nightlog.proto";

/// The schema of the night-log messages, as a `.proto` file. The descriptor embedded in every
/// night log ([`proto::file_descriptor_set`]) is this file, built in code; the structs of
/// [`proto`] encode it.
pub const NIGHTLOG_PROTO: &str = r#"syntax = "proto3";
package gravity_ft.nightlog;

// /ft/frames: one message per DIT. Log time = Exposure.start_ns + 1000 * time_us.
message Frame {
  uint32 exposure = 1;     // Exposure.index
  int64 time_us = 2;       // TIME, us since ESO PCR ACQ START
  repeated float pix = 3;  // PIX, sizey rows of sizex (DESIGN.md 7), ADU
}

// /ft/opdc: one message per OPDC row. A column the exposure does not have is unset (optional
// scalars) or empty (repeated); within one exposure every row has the same columns.
message OpdcRow {
  uint32 exposure = 1;
  int64 time_us = 2;                 // TIME
  optional int32 state = 3;          // STATE
  repeated float opd = 4;            // OPD (6, rad)
  repeated float piezo_dl_offset = 5;// PIEZO_DL_OFFSET (4, V)
  repeated float vlti_dl_offset = 6; // VLTI_DL_OFFSET (4, m)
  repeated float kalman_opd = 7;     // KALMAN_OPD (6, rad)
  repeated float kalman_piezo = 8;   // KALMAN_PIEZO (4, rad)
  optional int32 steps = 9;          // STEPS
  optional int32 baseline_state = 10;// BASELINE_STATE
  repeated double sim_u_piezo = 11;  // SIM_U_PIEZO (4, rad)
  repeated double sim_dl = 12;       // SIM_DL (4, m)
}

// One primary-header keyword, ESO hierarchical name without HIERARCH.
message Keyword {
  string name = 1;
  oneof value {
    bool bool_value = 2;
    int64 int_value = 3;
    double float_value = 4;
    string string_value = 5;
  }
  string comment = 6;
}

// One row of IMAGING_DETECTOR_FT.
message DetectorRegion {
  int32 region = 1;
  int32 detector = 2;
  repeated int32 ports = 3;    // 2
  int32 correlation = 4;
  string regname = 5;
  repeated double center = 6;  // 2
}

enum Polarization {
  POLARIZATION_UNSPECIFIED = 0;
  POLARIZATION_COMBINED = 1;
  POLARIZATION_SPLIT = 2;
}

// /ft/exposure: one message per exposure, logged at start_ns.
message Exposure {
  uint32 index = 1;                     // 0, 1, 2, ... in the night
  uint64 start_ns = 2;                  // acquisition start (log time of TIME = 0)
  string dpr_type = 3;                  // ESO DPR TYPE (copy, for viewers)
  repeated Keyword keywords = 4;        // primary header, in order
  repeated DetectorRegion regions = 5;  // IMAGING_DETECTOR_FT
  repeated double wavelengths_m = 6;    // OI_WAVELENGTH EFF_WAVE
  repeated double bandwidths_m = 7;     // OI_WAVELENGTH EFF_BAND
  uint32 nx = 8;                        // pixels per output
  Polarization polarization = 9;
  uint32 sizex = 10;                    // 24 nx
  uint32 sizey = 11;                    // nwave npol
}

// /ft/events
message Event {
  uint64 time_ns = 1;              // = log time
  string kind = 2;                 // EXPOSURE_START, EXPOSURE_END, STATE, ...
  string text = 3;
  optional uint32 exposure = 4;    // the exposure open when the event was written
}
"#;

/// The protobuf messages of a night log (hand-written `prost` structs matching
/// [`NIGHTLOG_PROTO`]) and the `FileDescriptorSet` embedded as their schema.
pub mod proto {
    use super::{PROTO_FILE, PROTO_PACKAGE};
    use prost_types::field_descriptor_proto::{Label, Type};
    use prost_types::{
        DescriptorProto, EnumDescriptorProto, EnumValueDescriptorProto, FieldDescriptorProto,
        FileDescriptorProto, FileDescriptorSet, OneofDescriptorProto,
    };

    /// `/ft/frames`: one DIT.
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Frame {
        /// Exposure index.
        #[prost(uint32, tag = "1")]
        pub exposure: u32,
        /// `TIME` (µs since the acquisition start).
        #[prost(int64, tag = "2")]
        pub time_us: i64,
        /// `PIX` (ADU).
        #[prost(float, repeated, tag = "3")]
        pub pix: Vec<f32>,
    }

    /// `/ft/opdc`: one OPDC row; absent columns are `None` or empty.
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct OpdcRow {
        /// Exposure index.
        #[prost(uint32, tag = "1")]
        pub exposure: u32,
        /// `TIME` (µs).
        #[prost(int64, tag = "2")]
        pub time_us: i64,
        /// `STATE`.
        #[prost(int32, optional, tag = "3")]
        pub state: Option<i32>,
        /// `OPD` (6).
        #[prost(float, repeated, tag = "4")]
        pub opd: Vec<f32>,
        /// `PIEZO_DL_OFFSET` (4).
        #[prost(float, repeated, tag = "5")]
        pub piezo_dl_offset: Vec<f32>,
        /// `VLTI_DL_OFFSET` (4).
        #[prost(float, repeated, tag = "6")]
        pub vlti_dl_offset: Vec<f32>,
        /// `KALMAN_OPD` (6).
        #[prost(float, repeated, tag = "7")]
        pub kalman_opd: Vec<f32>,
        /// `KALMAN_PIEZO` (4).
        #[prost(float, repeated, tag = "8")]
        pub kalman_piezo: Vec<f32>,
        /// `STEPS`.
        #[prost(int32, optional, tag = "9")]
        pub steps: Option<i32>,
        /// `BASELINE_STATE`.
        #[prost(int32, optional, tag = "10")]
        pub baseline_state: Option<i32>,
        /// `SIM_U_PIEZO` (4).
        #[prost(double, repeated, tag = "11")]
        pub sim_u_piezo: Vec<f64>,
        /// `SIM_DL` (4).
        #[prost(double, repeated, tag = "12")]
        pub sim_dl: Vec<f64>,
    }

    /// One header keyword.
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Keyword {
        /// Name.
        #[prost(string, tag = "1")]
        pub name: String,
        /// Typed value.
        #[prost(oneof = "keyword::Value", tags = "2, 3, 4, 5")]
        pub value: Option<keyword::Value>,
        /// Comment.
        #[prost(string, tag = "6")]
        pub comment: String,
    }

    /// The `value` oneof of [`Keyword`].
    pub mod keyword {
        /// A typed keyword value.
        #[derive(Clone, PartialEq, prost::Oneof)]
        pub enum Value {
            /// Logical.
            #[prost(bool, tag = "2")]
            BoolValue(bool),
            /// Integer.
            #[prost(int64, tag = "3")]
            IntValue(i64),
            /// Real.
            #[prost(double, tag = "4")]
            FloatValue(f64),
            /// String.
            #[prost(string, tag = "5")]
            StringValue(String),
        }
    }

    /// One `IMAGING_DETECTOR_FT` row.
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct DetectorRegion {
        /// `REGION`.
        #[prost(int32, tag = "1")]
        pub region: i32,
        /// `DETECTOR`.
        #[prost(int32, tag = "2")]
        pub detector: i32,
        /// `PORTS` (2).
        #[prost(int32, repeated, tag = "3")]
        pub ports: Vec<i32>,
        /// `CORRELATION`.
        #[prost(int32, tag = "4")]
        pub correlation: i32,
        /// `REGNAME`.
        #[prost(string, tag = "5")]
        pub regname: String,
        /// `CENTER` (2).
        #[prost(double, repeated, tag = "6")]
        pub center: Vec<f64>,
    }

    /// Polarization mode.
    #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, prost::Enumeration)]
    #[repr(i32)]
    pub enum Polarization {
        /// Not set (invalid in a night log).
        Unspecified = 0,
        /// COMBINED.
        Combined = 1,
        /// SPLIT.
        Split = 2,
    }

    /// `/ft/exposure`: one exposure.
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Exposure {
        /// Index in the night.
        #[prost(uint32, tag = "1")]
        pub index: u32,
        /// Acquisition start (ns).
        #[prost(uint64, tag = "2")]
        pub start_ns: u64,
        /// `ESO DPR TYPE`.
        #[prost(string, tag = "3")]
        pub dpr_type: String,
        /// Primary header.
        #[prost(message, repeated, tag = "4")]
        pub keywords: Vec<Keyword>,
        /// `IMAGING_DETECTOR_FT`.
        #[prost(message, repeated, tag = "5")]
        pub regions: Vec<DetectorRegion>,
        /// `EFF_WAVE` (m).
        #[prost(double, repeated, tag = "6")]
        pub wavelengths_m: Vec<f64>,
        /// `EFF_BAND` (m).
        #[prost(double, repeated, tag = "7")]
        pub bandwidths_m: Vec<f64>,
        /// Pixels per output.
        #[prost(uint32, tag = "8")]
        pub nx: u32,
        /// Polarization mode.
        #[prost(enumeration = "Polarization", tag = "9")]
        pub polarization: i32,
        /// Image width.
        #[prost(uint32, tag = "10")]
        pub sizex: u32,
        /// Image height.
        #[prost(uint32, tag = "11")]
        pub sizey: u32,
    }

    /// `/ft/events`: one event.
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Event {
        /// Time (ns, = log time).
        #[prost(uint64, tag = "1")]
        pub time_ns: u64,
        /// Kind.
        #[prost(string, tag = "2")]
        pub kind: String,
        /// Free text.
        #[prost(string, tag = "3")]
        pub text: String,
        /// Exposure open when the event was written.
        #[prost(uint32, optional, tag = "4")]
        pub exposure: Option<u32>,
    }

    /// The first field of [`Frame`] and [`OpdcRow`] (the rest is skipped when decoding).
    #[derive(Clone, PartialEq, prost::Message)]
    pub(super) struct ExposureTag {
        #[prost(uint32, tag = "1")]
        pub exposure: u32,
    }

    /// The first two fields of [`Frame`] and [`OpdcRow`].
    #[derive(Clone, PartialEq, prost::Message)]
    pub(super) struct TimeTag {
        #[prost(uint32, tag = "1")]
        pub exposure: u32,
        #[prost(int64, tag = "2")]
        pub time_us: i64,
    }

    /// Schema names (fully qualified message names) of the four channels.
    pub const FRAME: &str = "gravity_ft.nightlog.Frame";
    /// See [`FRAME`].
    pub const OPDC_ROW: &str = "gravity_ft.nightlog.OpdcRow";
    /// See [`FRAME`].
    pub const EXPOSURE: &str = "gravity_ft.nightlog.Exposure";
    /// See [`FRAME`].
    pub const EVENT: &str = "gravity_ft.nightlog.Event";

    fn camel(name: &str) -> String {
        let mut out = String::with_capacity(name.len());
        let mut up = false;
        for c in name.chars() {
            if c == '_' {
                up = true;
            } else if up {
                out.extend(c.to_uppercase());
                up = false;
            } else {
                out.push(c);
            }
        }
        out
    }

    struct Msg {
        d: DescriptorProto,
    }

    impl Msg {
        fn new(name: &str) -> Msg {
            Msg {
                d: DescriptorProto {
                    name: Some(name.into()),
                    ..Default::default()
                },
            }
        }

        fn add(mut self, name: &str, number: i32, ty: Type, label: Label) -> Msg {
            self.d.field.push(FieldDescriptorProto {
                name: Some(name.into()),
                number: Some(number),
                label: Some(label as i32),
                r#type: Some(ty as i32),
                json_name: Some(camel(name)),
                ..Default::default()
            });
            self
        }

        fn one(self, name: &str, number: i32, ty: Type) -> Msg {
            self.add(name, number, ty, Label::Optional)
        }

        fn rep(self, name: &str, number: i32, ty: Type) -> Msg {
            self.add(name, number, ty, Label::Repeated)
        }

        fn typed(
            mut self,
            name: &str,
            number: i32,
            ty: Type,
            label: Label,
            type_name: &str,
        ) -> Msg {
            self = self.add(name, number, ty, label);
            if let Some(f) = self.d.field.last_mut() {
                f.type_name = Some(format!(".{PROTO_PACKAGE}.{type_name}"));
            }
            self
        }

        /// A proto3 `optional` scalar: a field in its own synthetic oneof `_name` (synthetic
        /// oneofs come after the real ones).
        fn opt(mut self, name: &str, number: i32, ty: Type) -> Msg {
            let k = self.d.oneof_decl.len() as i32;
            self.d.oneof_decl.push(OneofDescriptorProto {
                name: Some(format!("_{name}")),
                options: None,
            });
            self = self.one(name, number, ty);
            if let Some(f) = self.d.field.last_mut() {
                f.oneof_index = Some(k);
                f.proto3_optional = Some(true);
            }
            self
        }

        /// A member of the real oneof number `k`.
        fn member(mut self, k: i32, name: &str, number: i32, ty: Type) -> Msg {
            self = self.one(name, number, ty);
            if let Some(f) = self.d.field.last_mut() {
                f.oneof_index = Some(k);
            }
            self
        }

        fn oneof(mut self, name: &str) -> Msg {
            self.d.oneof_decl.push(OneofDescriptorProto {
                name: Some(name.into()),
                options: None,
            });
            self
        }
    }

    /// The `.proto` of [`super::NIGHTLOG_PROTO`] as a `FileDescriptorProto`.
    pub fn file_descriptor() -> FileDescriptorProto {
        use Type::*;
        let frame = Msg::new("Frame")
            .one("exposure", 1, Uint32)
            .one("time_us", 2, Int64)
            .rep("pix", 3, Float);
        let opdc = Msg::new("OpdcRow")
            .one("exposure", 1, Uint32)
            .one("time_us", 2, Int64)
            .opt("state", 3, Int32)
            .rep("opd", 4, Float)
            .rep("piezo_dl_offset", 5, Float)
            .rep("vlti_dl_offset", 6, Float)
            .rep("kalman_opd", 7, Float)
            .rep("kalman_piezo", 8, Float)
            .opt("steps", 9, Int32)
            .opt("baseline_state", 10, Int32)
            .rep("sim_u_piezo", 11, Double)
            .rep("sim_dl", 12, Double);
        let keyword = Msg::new("Keyword")
            .oneof("value")
            .one("name", 1, String)
            .member(0, "bool_value", 2, Bool)
            .member(0, "int_value", 3, Int64)
            .member(0, "float_value", 4, Double)
            .member(0, "string_value", 5, String)
            .one("comment", 6, String);
        let region = Msg::new("DetectorRegion")
            .one("region", 1, Int32)
            .one("detector", 2, Int32)
            .rep("ports", 3, Int32)
            .one("correlation", 4, Int32)
            .one("regname", 5, String)
            .rep("center", 6, Double);
        let exposure = Msg::new("Exposure")
            .one("index", 1, Uint32)
            .one("start_ns", 2, Uint64)
            .one("dpr_type", 3, String)
            .typed("keywords", 4, Message, Label::Repeated, "Keyword")
            .typed("regions", 5, Message, Label::Repeated, "DetectorRegion")
            .rep("wavelengths_m", 6, Double)
            .rep("bandwidths_m", 7, Double)
            .one("nx", 8, Uint32)
            .typed("polarization", 9, Enum, Label::Optional, "Polarization")
            .one("sizex", 10, Uint32)
            .one("sizey", 11, Uint32);
        let event = Msg::new("Event")
            .one("time_ns", 1, Uint64)
            .one("kind", 2, String)
            .one("text", 3, String)
            .opt("exposure", 4, Uint32);
        let value = |name: &str, number: i32| EnumValueDescriptorProto {
            name: Some(name.into()),
            number: Some(number),
            options: None,
        };
        let polarization = EnumDescriptorProto {
            name: Some("Polarization".into()),
            value: vec![
                value("POLARIZATION_UNSPECIFIED", 0),
                value("POLARIZATION_COMBINED", 1),
                value("POLARIZATION_SPLIT", 2),
            ],
            ..Default::default()
        };
        FileDescriptorProto {
            name: Some(PROTO_FILE.into()),
            package: Some(PROTO_PACKAGE.into()),
            message_type: [frame, opdc, keyword, region, exposure, event]
                .into_iter()
                .map(|m| m.d)
                .collect(),
            enum_type: vec![polarization],
            syntax: Some("proto3".into()),
            ..Default::default()
        }
    }

    /// The schema data of every night-log channel: a `FileDescriptorSet` with
    /// [`file_descriptor`] (no imports).
    pub fn file_descriptor_set() -> FileDescriptorSet {
        FileDescriptorSet {
            file: vec![file_descriptor()],
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Writer
// ---------------------------------------------------------------------------------------------

const CH_FRAMES: usize = 0;
const CH_OPDC: usize = 1;
const CH_EXPOSURE: usize = 2;
const CH_EVENTS: usize = 3;

/// Log time of `TIME` = `time_us` in an exposure that started at `start_ns`.
fn log_time(start_ns: u64, time_us: i64) -> Option<u64> {
    u64::try_from(start_ns as i128 + time_us as i128 * 1000).ok()
}

fn file_error(path: &Path, message: impl Into<String>) -> IoError {
    IoError::File {
        file: path.to_path_buf(),
        message: message.into(),
    }
}

/// The open exposure of a writer.
struct OpenExposure {
    index: u32,
    start_ns: u64,
    npix: usize,
    n_frames: u64,
    n_opdc: u64,
    opdc_columns: Option<Vec<&'static str>>,
    last_ns: u64,
}

/// Writes a night log (see the [module documentation](self)).
///
/// ```no_run
/// # use gravity_ft::io::mcap::NightLogWriter;
/// # fn f(h: &gravity_ft::io::Header, l: &gravity_ft::io::Layout, b: &gravity_ft::io::FrameBlock)
/// #     -> Result<(), gravity_ft::io::IoError> {
/// let mut w = NightLogWriter::create(std::path::Path::new("night.mcap"), false)?;
/// w.begin_exposure(h, l, 1_700_000_000_000_000_000)?;
/// w.write_frames(b)?;
/// w.end_exposure()?;
/// w.finish()
/// # }
/// ```
pub struct NightLogWriter {
    path: PathBuf,
    /// The file being written (`io::atomic`), renamed into place by `finish`.
    target: Option<super::atomic::AtomicFile>,
    force: bool,
    mcap: Option<::mcap::Writer<BufWriter<File>>>,
    channels: [u16; 4],
    sequence: [u32; 4],
    n_exposures: usize,
    open: Option<OpenExposure>,
    buf: Vec<u8>,
    frame: proto::Frame,
}

impl NightLogWriter {
    /// Start a night log at `path`. The data go to a temporary file next to it, renamed by
    /// [`finish`](Self::finish). An existing `path` is an error unless `force`.
    pub fn create(path: &Path, force: bool) -> Result<Self, IoError> {
        if !force && path.exists() {
            return Err(file_error(
                path,
                "already exists (use --force to overwrite)",
            ));
        }
        let target =
            super::atomic::AtomicFile::new(path, force).map_err(|e| file_error(path, e.message))?;
        let file = target.create().map_err(|e| file_error(path, e.message))?;
        let options = ::mcap::WriteOptions::new()
            .compression(Some(::mcap::Compression::Zstd))
            .compression_threads(0)
            .library(format!(
                "gravity-ft {} ({})",
                env!("CARGO_PKG_VERSION"),
                ::mcap::LIBRARY_IDENTIFIER
            ));
        let mut w = NightLogWriter {
            path: path.to_path_buf(),
            target: Some(target),
            force,
            mcap: None,
            channels: [0; 4],
            sequence: [0; 4],
            n_exposures: 0,
            open: None,
            buf: Vec::with_capacity(4096),
            frame: proto::Frame::default(),
        };
        // From here on, an error drops `w`, which removes the temporary file.
        let mut mcap = options
            .create(BufWriter::with_capacity(1 << 20, file))
            .map_err(|e| w.err(e))?;
        let schema = proto::file_descriptor_set().encode_to_vec();
        let topics = [
            (TOPIC_FRAMES, proto::FRAME),
            (TOPIC_OPDC, proto::OPDC_ROW),
            (TOPIC_EXPOSURE, proto::EXPOSURE),
            (TOPIC_EVENTS, proto::EVENT),
        ];
        for (k, (topic, schema_name)) in topics.into_iter().enumerate() {
            let sid = mcap
                .add_schema(schema_name, "protobuf", &schema)
                .map_err(|e| w.err(e))?;
            w.channels[k] = mcap
                .add_channel(sid, topic, "protobuf", &BTreeMap::new())
                .map_err(|e| w.err(e))?;
        }
        w.mcap = Some(mcap);
        Ok(w)
    }

    fn err(&self, e: impl std::fmt::Display) -> IoError {
        file_error(
            &self.path,
            match &self.target {
                Some(t) => format!(
                    "writing the night log (temporary file {}): {e}",
                    t.tmp().display()
                ),
                None => format!("writing the night log: {e}"),
            },
        )
    }

    fn content(&self, channel: &str, column: Option<&str>, message: impl Into<String>) -> IoError {
        IoError::content(&self.path, channel, column, message)
    }

    /// Encode `msg` and write it on channel `ch` at `time_ns`.
    fn put(&mut self, ch: usize, time_ns: u64, msg: &impl prost::Message) -> Result<(), IoError> {
        self.buf.clear();
        msg.encode(&mut self.buf).map_err(|e| self.err(e))?;
        let header = MessageHeader {
            channel_id: self.channels[ch],
            sequence: self.sequence[ch],
            log_time: time_ns,
            publish_time: time_ns,
        };
        self.sequence[ch] = self.sequence[ch].wrapping_add(1);
        let result = match self.mcap.as_mut() {
            Some(w) => w.write_to_known_channel(&header, &self.buf),
            None => return Err(self.err("the writer is closed")),
        };
        result.map_err(|e| self.err(e))
    }

    fn open_exposure(&self, what: &str) -> Result<&OpenExposure, IoError> {
        self.open.as_ref().ok_or_else(|| {
            file_error(
                &self.path,
                format!("{what} outside an exposure (call begin_exposure first)"),
            )
        })
    }

    /// Start exposure number [return value] (0, 1, …) whose acquisition started at `start_ns`
    /// (the log time of `TIME` = 0). Writes the exposure message and an `EXPOSURE_START` event.
    pub fn begin_exposure(
        &mut self,
        header: &Header,
        layout: &Layout,
        start_ns: u64,
    ) -> Result<usize, IoError> {
        if let Some(open) = &self.open {
            return Err(file_error(
                &self.path,
                format!(
                    "begin_exposure: exposure {} is still open (call end_exposure)",
                    open.index
                ),
            ));
        }
        layout.validate().map_err(|e| {
            self.content(
                TOPIC_EXPOSURE,
                None,
                format!("exposure {}: {e}", self.n_exposures),
            )
        })?;
        let index = u32::try_from(self.n_exposures).map_err(|_| self.err("too many exposures"))?;
        let msg = exposure_to_proto(index, start_ns, header, layout);
        // Each exposure starts a chunk: the reader then decompresses only the first chunk of an
        // exposure to index it.
        if let Some(w) = self.mcap.as_mut() {
            let r = w.flush();
            r.map_err(|e| self.err(e))?;
        }
        self.put(CH_EXPOSURE, start_ns, &msg)?;
        self.open = Some(OpenExposure {
            index,
            start_ns,
            npix: layout.npix(),
            n_frames: 0,
            n_opdc: 0,
            opdc_columns: None,
            last_ns: start_ns,
        });
        let text = format!(
            "exposure {index} {}",
            if msg.dpr_type.is_empty() {
                "?"
            } else {
                &msg.dpr_type
            }
        );
        self.event(start_ns, EVENT_EXPOSURE_START, &text)?;
        self.n_exposures += 1;
        Ok(index as usize)
    }

    /// Write a block of frames of the open exposure (`PIX` must hold `npix` pixels per frame).
    pub fn write_frames(&mut self, block: &FrameBlock) -> Result<(), IoError> {
        let (index, start_ns, npix) = {
            let o = self.open_exposure("write_frames")?;
            (o.index, o.start_ns, o.npix)
        };
        if block.pix.len() != block.len() * npix {
            return Err(self.content(
                TOPIC_FRAMES,
                Some("PIX"),
                format!(
                    "exposure {index}: {} pixels for {} frames, the layout has {npix} pixels per frame",
                    block.pix.len(),
                    block.len()
                ),
            ));
        }
        let mut frame = std::mem::take(&mut self.frame);
        let mut result = Ok(());
        let mut last = None;
        let mut written = 0u64;
        for (i, &t) in block.time_us.iter().enumerate() {
            let Some(ns) = log_time(start_ns, t) else {
                result = Err(self.content(
                    TOPIC_FRAMES,
                    Some("TIME"),
                    format!("exposure {index}: TIME {t} µs before the start of the log time scale"),
                ));
                break;
            };
            frame.exposure = index;
            frame.time_us = t;
            frame.pix.clear();
            frame.pix.extend_from_slice(block.frame(i, npix));
            if let Err(e) = self.put(CH_FRAMES, ns, &frame) {
                result = Err(e);
                break;
            }
            written += 1;
            last = Some(ns);
        }
        self.frame = frame;
        if let Some(o) = self.open.as_mut() {
            o.n_frames += written;
            if let Some(ns) = last {
                o.last_ns = o.last_ns.max(ns);
            }
        }
        result
    }

    /// Write OPDC rows of the open exposure: all at once or in pieces; every piece of an
    /// exposure must have the same columns.
    pub fn write_opdc(&mut self, opdc: &Opdc) -> Result<(), IoError> {
        let (index, start_ns) = {
            let o = self.open_exposure("write_opdc")?;
            (o.index, o.start_ns)
        };
        let n = opdc.len();
        if n == 0 {
            return Ok(());
        }
        let columns = opdc.columns_present();
        if let Some(previous) = self.open.as_ref().and_then(|o| o.opdc_columns.as_ref()) {
            if *previous != columns {
                return Err(self.content(
                    TOPIC_OPDC,
                    None,
                    format!(
                        "exposure {index}: OPDC piece with columns {} after pieces with {}",
                        columns.join(","),
                        previous.join(",")
                    ),
                ));
            }
        }
        let lengths: [(&str, Option<usize>); 10] = [
            ("STATE", opdc.state.as_ref().map(Vec::len)),
            ("OPD", opdc.opd.as_ref().map(Vec::len)),
            (
                "PIEZO_DL_OFFSET",
                opdc.piezo_dl_offset.as_ref().map(Vec::len),
            ),
            ("VLTI_DL_OFFSET", opdc.vlti_dl_offset.as_ref().map(Vec::len)),
            ("KALMAN_OPD", opdc.kalman_opd.as_ref().map(Vec::len)),
            ("KALMAN_PIEZO", opdc.kalman_piezo.as_ref().map(Vec::len)),
            ("STEPS", opdc.steps.as_ref().map(Vec::len)),
            ("BASELINE_STATE", opdc.baseline_state.as_ref().map(Vec::len)),
            ("SIM_U_PIEZO", opdc.sim_u_piezo.as_ref().map(Vec::len)),
            ("SIM_DL", opdc.sim_dl.as_ref().map(Vec::len)),
        ];
        for (name, len) in lengths {
            if let Some(len) = len {
                if len != n {
                    return Err(self.content(
                        TOPIC_OPDC,
                        Some(name),
                        format!("exposure {index}: {len} values for {n} rows of TIME"),
                    ));
                }
            }
        }
        if let Some(o) = self.open.as_mut() {
            o.opdc_columns = Some(columns);
        }
        let mut row = proto::OpdcRow {
            exposure: index,
            ..Default::default()
        };
        let mut last = None;
        let mut written = 0u64;
        let mut result = Ok(());
        for i in 0..n {
            let t = opdc.time_us[i];
            let Some(ns) = log_time(start_ns, t) else {
                result = Err(self.content(
                    TOPIC_OPDC,
                    Some("TIME"),
                    format!("exposure {index}: TIME {t} µs before the start of the log time scale"),
                ));
                break;
            };
            row.time_us = t;
            row.state = opdc.state.as_ref().map(|c| c[i]);
            set(&mut row.opd, opdc.opd.as_ref().map(|c| &c[i][..]));
            set(
                &mut row.piezo_dl_offset,
                opdc.piezo_dl_offset.as_ref().map(|c| &c[i][..]),
            );
            set(
                &mut row.vlti_dl_offset,
                opdc.vlti_dl_offset.as_ref().map(|c| &c[i][..]),
            );
            set(
                &mut row.kalman_opd,
                opdc.kalman_opd.as_ref().map(|c| &c[i][..]),
            );
            set(
                &mut row.kalman_piezo,
                opdc.kalman_piezo.as_ref().map(|c| &c[i][..]),
            );
            row.steps = opdc.steps.as_ref().map(|c| c[i]);
            row.baseline_state = opdc.baseline_state.as_ref().map(|c| c[i]);
            set(
                &mut row.sim_u_piezo,
                opdc.sim_u_piezo.as_ref().map(|c| &c[i][..]),
            );
            set(&mut row.sim_dl, opdc.sim_dl.as_ref().map(|c| &c[i][..]));
            if let Err(e) = self.put(CH_OPDC, ns, &row) {
                result = Err(e);
                break;
            }
            written += 1;
            last = Some(ns);
        }
        if let Some(o) = self.open.as_mut() {
            o.n_opdc += written;
            if let Some(ns) = last {
                o.last_ns = o.last_ns.max(ns);
            }
        }
        result
    }

    /// Write an event at `time_ns` (absolute, the log time scale). Within an exposure the event
    /// carries its index.
    pub fn event(&mut self, time_ns: u64, kind: &str, text: &str) -> Result<(), IoError> {
        let msg = proto::Event {
            time_ns,
            kind: kind.to_string(),
            text: text.to_string(),
            exposure: self.open.as_ref().map(|o| o.index),
        };
        self.put(CH_EVENTS, time_ns, &msg)
    }

    /// Close the open exposure with an `EXPOSURE_END` event at its last message.
    pub fn end_exposure(&mut self) -> Result<(), IoError> {
        let (index, last_ns, n_frames, n_opdc) = {
            let o = self.open_exposure("end_exposure")?;
            (o.index, o.last_ns, o.n_frames, o.n_opdc)
        };
        let text = format!("exposure {index}: {n_frames} frames, {n_opdc} OPDC rows");
        self.event(last_ns, EVENT_EXPOSURE_END, &text)?;
        self.open = None;
        Ok(())
    }

    /// Close an open exposure, write the summary and indexes, and move the file into place.
    pub fn finish(mut self) -> Result<(), IoError> {
        if self.open.is_some() {
            self.end_exposure()?;
        }
        let Some(mut w) = self.mcap.take() else {
            return Err(self.err("the writer is closed"));
        };
        let finished = w.finish();
        let inner = w.into_inner();
        finished.map_err(|e| self.err(e))?;
        let file = inner.into_inner().map_err(|e| self.err(e.error()))?;
        file.sync_all().map_err(|e| self.err(e))?;
        drop(file);
        if !self.force && self.path.exists() {
            return Err(file_error(
                &self.path,
                "appeared while writing (use --force to overwrite)",
            ));
        }
        if let Some(t) = self.target.take() {
            t.commit().map_err(|e| file_error(&self.path, e.message))?;
        }
        Ok(())
    }
}

impl Drop for NightLogWriter {
    fn drop(&mut self) {
        if let Some(w) = self.mcap.take() {
            // `into_inner` skips the summary that dropping an mcap writer would write.
            drop(w.into_inner());
        }
        // Closed above; the temporary file goes with the target (removed unless renamed).
        drop(self.target.take());
    }
}

fn set<T: Copy>(dst: &mut Vec<T>, src: Option<&[T]>) {
    dst.clear();
    if let Some(s) = src {
        dst.extend_from_slice(s);
    }
}

fn exposure_to_proto(
    index: u32,
    start_ns: u64,
    header: &Header,
    layout: &Layout,
) -> proto::Exposure {
    use proto::keyword::Value;
    proto::Exposure {
        index,
        start_ns,
        dpr_type: header
            .string("ESO DPR TYPE")
            .unwrap_or("")
            .trim()
            .to_string(),
        keywords: header
            .keywords
            .iter()
            .map(|k| proto::Keyword {
                name: k.name.clone(),
                value: Some(match &k.value {
                    KeyValue::Bool(b) => Value::BoolValue(*b),
                    KeyValue::Int(i) => Value::IntValue(*i),
                    KeyValue::Float(x) => Value::FloatValue(*x),
                    KeyValue::Str(s) => Value::StringValue(s.clone()),
                }),
                comment: k.comment.clone(),
            })
            .collect(),
        regions: layout
            .regions
            .iter()
            .map(|r| proto::DetectorRegion {
                region: r.region,
                detector: r.detector,
                ports: r.ports.to_vec(),
                correlation: r.correlation,
                regname: r.regname.clone(),
                center: r.center.to_vec(),
            })
            .collect(),
        wavelengths_m: layout.wavelengths_m.clone(),
        bandwidths_m: layout.bandwidths_m.clone(),
        nx: layout.nx as u32,
        polarization: match layout.polarization {
            Polarization::Combined => proto::Polarization::Combined,
            Polarization::Split => proto::Polarization::Split,
        } as i32,
        sizex: layout.sizex() as u32,
        sizey: layout.sizey() as u32,
    }
}

// ---------------------------------------------------------------------------------------------
// Reader
// ---------------------------------------------------------------------------------------------

/// Largest chunk (compressed or not) the reader accepts: a corrupt length must not become an
/// allocation of many GB.
const MAX_CHUNK_BYTES: u64 = 1 << 28;

/// One exposure of a night log, as listed by [`NightLog::exposures`].
#[derive(Debug, Clone, PartialEq)]
pub struct ExposureInfo {
    /// Index of the exposure in the night (the `index` of its exposure message).
    pub index: usize,
    /// `ESO DPR TYPE`, when recognised.
    pub dpr_type: Option<DprType>,
    /// Acquisition start (ns, the log time of `TIME` = 0).
    pub start_ns: u64,
    /// Number of frames.
    pub n_frames: usize,
    /// Number of OPDC rows.
    pub n_opdc: usize,
    /// Primary header.
    pub header: Header,
    /// Detector layout.
    pub layout: Layout,
    /// In a night log whose writer did not finish: what of this exposure is missing (its
    /// frames and OPDC rows on disk end without its `EXPOSURE_END` event). `None` when whole.
    pub incomplete: Option<String>,
}

/// One message of `/ft/events`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NightEvent {
    /// Time (ns, the log time scale).
    pub time_ns: u64,
    /// Kind ([`EVENT_EXPOSURE_START`], [`EVENT_EXPOSURE_END`], [`EVENT_STATE`], …).
    pub kind: String,
    /// Free text.
    pub text: String,
    /// Index of the exposure open when the event was written.
    pub exposure: Option<usize>,
}

/// Where a chunk is in the file.
#[derive(Debug, Clone, Copy)]
struct ChunkLoc {
    offset: u64,
    length: u64,
}

/// `count` consecutive messages of one channel in chunk `chunk`, after `skip` messages of that
/// channel belonging to other exposures; `first` is the number, in the exposure, of the first.
#[derive(Debug, Clone, Copy)]
struct Span {
    chunk: usize,
    skip: usize,
    count: usize,
    first: usize,
}

#[derive(Debug, Clone, Copy)]
struct ChannelIds {
    frames: u16,
    opdc: u16,
    exposure: u16,
    events: u16,
}

#[derive(Debug, Clone, Default)]
struct ExposureSpans {
    frames: Vec<Span>,
    opdc: Vec<Span>,
}

fn push_span(spans: &mut Vec<Span>, chunk: usize, at: usize) {
    if let Some(s) = spans.last_mut() {
        if s.chunk == chunk && s.skip + s.count == at {
            s.count += 1;
            return;
        }
    }
    let first = spans.last().map_or(0, |s| s.first + s.count);
    spans.push(Span {
        chunk,
        skip: at,
        count: 1,
        first,
    });
}

fn total(spans: &[Span]) -> usize {
    spans.last().map_or(0, |s| s.first + s.count)
}

/// A night log opened for reading (see the [module documentation](self)).
pub struct NightLog {
    path: PathBuf,
    chunks: Arc<Vec<ChunkLoc>>,
    channels: ChannelIds,
    exposures: Vec<ExposureInfo>,
    spans: Vec<ExposureSpans>,
    events: Vec<NightEvent>,
}

impl std::fmt::Debug for NightLog {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("NightLog")
            .field("path", &self.path)
            .field("exposures", &self.exposures.len())
            .field("events", &self.events.len())
            .field("chunks", &self.chunks.len())
            .finish()
    }
}

fn read_summary(path: &Path, file: &mut File, len: u64) -> Result<::mcap::Summary, IoError> {
    use ::mcap::sans_io::{SummaryReadEvent, SummaryReader, SummaryReaderOptions};
    let bad = |e: String| {
        IoError::content(
            path,
            "MCAP summary",
            None,
            format!("not a complete night log (truncated, or its writer did not finish): {e}"),
        )
    };
    let mut reader = SummaryReader::new_with_options(
        SummaryReaderOptions::default()
            .with_file_size(len)
            .with_record_length_limit(MAX_CHUNK_BYTES as usize),
    );
    while let Some(event) = reader.next_event() {
        match event.map_err(|e| bad(e.to_string()))? {
            SummaryReadEvent::ReadRequest(n) => {
                let got = file
                    .read(reader.insert(n))
                    .map_err(|e| file_error(path, e.to_string()))?;
                reader.notify_read(got);
            }
            SummaryReadEvent::SeekRequest(to) => {
                let pos = file.seek(to).map_err(|e| bad(e.to_string()))?;
                reader.notify_seeked(pos);
            }
        }
    }
    let summary = reader
        .finish()
        .ok_or_else(|| bad("no summary section".into()))?;
    check_summary_crc(file, len).map_err(bad)?;
    Ok(summary)
}

/// The footer's `summary_crc` (CRC32 of the bytes from the summary's start through the footer's
/// `summary_offset_start`), which the mcap crate's reader does not check: a changed byte of the
/// summary (a channel's id, say) would otherwise read as another night. 0 means not written.
fn check_summary_crc(file: &mut File, len: u64) -> Result<(), String> {
    // Footer record (opcode, length, summary_start, summary_offset_start, summary_crc) and the
    // closing magic.
    const FOOTER: u64 = 1 + 8 + 8 + 8 + 4;
    if len < FOOTER + 8 + 8 {
        return Err("too short for a footer".into());
    }
    let at = len - 8 - FOOTER;
    let mut f = [0u8; FOOTER as usize];
    file.seek(SeekFrom::Start(at))
        .and_then(|_| file.read_exact(&mut f))
        .map_err(|e| format!("cannot read the footer: {e}"))?;
    let u64_at = |i: usize| u64::from_le_bytes(f[i..i + 8].try_into().unwrap_or_default());
    let (start, crc) = (
        u64_at(9),
        u32::from_le_bytes(f[25..29].try_into().unwrap_or_default()),
    );
    if f[0] != 0x02 || crc == 0 || start == 0 {
        return Ok(());
    }
    if start >= at {
        return Err(format!(
            "the footer's summary start {start} is past the footer"
        ));
    }
    let mut bytes = vec![0u8; (at - start) as usize];
    file.seek(SeekFrom::Start(start))
        .and_then(|_| file.read_exact(&mut bytes))
        .map_err(|e| format!("cannot read the summary: {e}"))?;
    let mut h = crc32fast::Hasher::new();
    h.update(&bytes);
    h.update(&f[..25]);
    if h.finalize() != crc {
        return Err("the summary section is damaged (its CRC does not match)".into());
    }
    Ok(())
}

/// The summary of a night log whose writer did not finish (no summary section; the last
/// chunk cut short): the file's records walked from the start, every chunk that is whole
/// (length within the file, CRC and decompression good) kept with the schemas and channels
/// it declares, up to the first record that is not. The chunk indexes carry no message
/// indexes, so [`NightLog::open`] reads every message of every chunk. Also returns what was
/// lost, for a note.
fn recover_summary(
    path: &Path,
    file: &mut File,
    len: u64,
) -> Result<(::mcap::Summary, String), IoError> {
    use ::mcap::records::{ChunkIndex, Record};
    let mut magic = [0u8; 8];
    file.seek(SeekFrom::Start(0))
        .and_then(|_| file.read_exact(&mut magic))
        .map_err(|e| file_error(path, format!("not an MCAP file: {e}")))?;
    if &magic != b"\x89MCAP0\r\n" {
        return Err(file_error(path, "not an MCAP file (bad magic)"));
    }
    let mut summary = ::mcap::Summary::default();
    let mut schemas: HashMap<u16, Arc<::mcap::Schema<'static>>> = HashMap::new();
    let mut pending: Vec<::mcap::records::Channel> = Vec::new();
    let mut buf = Vec::new();
    let mut pos = 8u64;
    let end = loop {
        let mut h = [0u8; 9];
        if pos + 9 > len
            || file
                .seek(SeekFrom::Start(pos))
                .and_then(|_| file.read_exact(&mut h))
                .is_err()
        {
            break format!("the file ends at byte {len}, inside a record's header");
        }
        let opcode = h[0];
        let length = u64::from_le_bytes(h[1..9].try_into().unwrap_or_default());
        let Some(next) = pos.checked_add(9).and_then(|p| p.checked_add(length)) else {
            break format!("record at byte {pos} has an impossible length");
        };
        if next > len {
            break format!(
                "the record at byte {pos} (opcode {opcode:#04x}) needs {} bytes, the file has {}",
                length,
                len - pos - 9
            );
        }
        match opcode {
            0x06 => {
                let loc = ChunkLoc {
                    offset: pos,
                    length: 9 + length,
                };
                let mut found = vec![];
                let whole = for_each_record(file, path, "MCAP chunk", loc, &mut buf, |r| {
                    match r {
                        Record::Schema { header, data } => {
                            schemas.insert(
                                header.id,
                                Arc::new(::mcap::Schema {
                                    id: header.id,
                                    name: header.name,
                                    encoding: header.encoding,
                                    data: std::borrow::Cow::Owned(data.into_owned()),
                                }),
                            );
                        }
                        Record::Channel(c) => found.push(c),
                        _ => {}
                    }
                    Ok(())
                });
                if let Err(e) = whole {
                    break format!("the chunk at byte {pos} is damaged ({e})");
                }
                pending.extend(found);
                summary.chunk_indexes.push(ChunkIndex {
                    message_start_time: 0,
                    message_end_time: 0,
                    chunk_start_offset: pos,
                    chunk_length: 9 + length,
                    message_index_offsets: Default::default(),
                    message_index_length: 0,
                    compression: String::new(),
                    compressed_size: 0,
                    uncompressed_size: 0,
                });
            }
            // Data end, footer: the data section is whole, only the summary is not.
            0x0F | 0x02 => break "no summary section".into(),
            _ => {}
        }
        pos = next;
    };
    for c in pending {
        summary.channels.insert(
            c.id,
            Arc::new(::mcap::Channel {
                id: c.id,
                topic: c.topic,
                schema: schemas.get(&c.schema_id).cloned(),
                message_encoding: c.message_encoding,
                metadata: c.metadata,
            }),
        );
    }
    summary.schemas = schemas;
    let note = format!(
        "the night log's writer did not finish (no summary): {} whole chunks read by walking \
         the file; {end}",
        summary.chunk_indexes.len()
    );
    Ok((summary, note))
}

/// Read chunk `loc` and call `f(header, data)` for each of its messages, in file order.
///
/// The chunk is decompressed whole and its CRC checked before any record is parsed, with every
/// record length bounded by the chunk's size: a corrupt file gives an error, never a huge
/// allocation.
fn for_each_message(
    file: &mut File,
    path: &Path,
    channel: &str,
    loc: ChunkLoc,
    buf: &mut Vec<u8>,
    mut f: impl FnMut(&MessageHeader, &[u8]) -> Result<(), IoError>,
) -> Result<(), IoError> {
    for_each_record(file, path, channel, loc, buf, |record| match record {
        ::mcap::records::Record::Message { header, data } => f(&header, &data),
        _ => Ok(()),
    })
}

/// Read chunk `loc` and call `f` with each of its records (messages, schemas, channels), in
/// file order, under the same checks as [`for_each_message`].
fn for_each_record(
    file: &mut File,
    path: &Path,
    channel: &str,
    loc: ChunkLoc,
    buf: &mut Vec<u8>,
    mut f: impl FnMut(::mcap::records::Record<'_>) -> Result<(), IoError>,
) -> Result<(), IoError> {
    use ::mcap::records::Record;
    use ::mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
    let bad = |m: String| {
        IoError::content(
            path,
            channel,
            None,
            format!("chunk at byte {}: {m}", loc.offset),
        )
    };
    if loc.length < 9 || loc.length > MAX_CHUNK_BYTES {
        return Err(bad(format!("implausible chunk length {}", loc.length)));
    }
    buf.resize(loc.length as usize, 0);
    file.seek(SeekFrom::Start(loc.offset))
        .and_then(|_| file.read_exact(buf))
        .map_err(|e| bad(format!("cannot read ({e}): file truncated?")))?;
    if buf[0] != 0x06 {
        return Err(bad(format!("not a chunk record (opcode {:#04x})", buf[0])));
    }
    let uncompressed =
        match ::mcap::parse_record(0x06, &buf[9..]).map_err(|e| bad(e.to_string()))? {
            Record::Chunk { header, .. } => header.uncompressed_size,
            _ => return Err(bad("not a chunk record".into())),
        };
    if uncompressed > MAX_CHUNK_BYTES {
        return Err(bad(format!("implausible uncompressed size {uncompressed}")));
    }
    let limit = uncompressed.max(loc.length) as usize + 64;
    let mut reader = LinearReader::new_with_options(
        LinearReaderOptions::default()
            .with_skip_start_magic(true)
            .with_skip_end_magic(true)
            .with_prevalidate_chunk_crcs(true)
            .with_record_length_limit(limit),
    );
    let mut rest: &[u8] = buf;
    while let Some(event) = reader.next_event() {
        match event.map_err(|e| bad(e.to_string()))? {
            LinearReadEvent::ReadRequest(need) => {
                let n = need.min(rest.len());
                reader.insert(n).copy_from_slice(&rest[..n]);
                reader.notify_read(n);
                rest = &rest[n..];
            }
            LinearReadEvent::Record { data, opcode } => {
                // Messages, schemas and channels; nothing else lives in a chunk.
                if matches!(opcode, 0x03..=0x05) {
                    f(::mcap::parse_record(opcode, data).map_err(|e| bad(e.to_string()))?)?;
                }
            }
        }
    }
    Ok(())
}

/// Number of messages of `channel` in a chunk, from the header of its message-index record at
/// `offset` (opcode, record length, channel id, byte length of the entries).
fn count_from_message_index(file: &mut File, offset: u64, channel: u16) -> Result<usize, String> {
    let mut h = [0u8; 15];
    file.seek(SeekFrom::Start(offset))
        .and_then(|_| file.read_exact(&mut h))
        .map_err(|e| format!("cannot read the message index at byte {offset}: {e}"))?;
    let record_len = u64::from_le_bytes([h[1], h[2], h[3], h[4], h[5], h[6], h[7], h[8]]);
    let ch = u16::from_le_bytes([h[9], h[10]]);
    let entries = u32::from_le_bytes([h[11], h[12], h[13], h[14]]) as u64;
    if h[0] != 0x07 || ch != channel || !entries.is_multiple_of(16) || record_len != 6 + entries {
        return Err(format!("bad message index record at byte {offset}"));
    }
    Ok((entries / 16) as usize)
}

fn exposure_from_proto(path: &Path, m: proto::Exposure) -> Result<ExposureInfo, IoError> {
    use proto::keyword::Value;
    let i = m.index;
    let bad = |column: &str, msg: String| {
        IoError::content(
            path,
            TOPIC_EXPOSURE,
            Some(column),
            format!("exposure {i}: {msg}"),
        )
    };
    let mut keywords = Vec::with_capacity(m.keywords.len());
    for k in m.keywords {
        let value = match k.value {
            Some(Value::BoolValue(b)) => KeyValue::Bool(b),
            Some(Value::IntValue(v)) => KeyValue::Int(v),
            Some(Value::FloatValue(x)) => KeyValue::Float(x),
            Some(Value::StringValue(s)) => KeyValue::Str(s),
            None => {
                return Err(bad(
                    "keywords",
                    format!("keyword {:?} has no value", k.name),
                ))
            }
        };
        keywords.push(Keyword {
            name: k.name,
            value,
            comment: k.comment,
        });
    }
    let mut regions = Vec::with_capacity(m.regions.len());
    for r in m.regions {
        let ports: [i32; 2] = r.ports.as_slice().try_into().map_err(|_| {
            bad(
                "regions",
                format!("region {}: {} PORTS (2 expected)", r.region, r.ports.len()),
            )
        })?;
        let center: [f64; 2] = r.center.as_slice().try_into().map_err(|_| {
            bad(
                "regions",
                format!(
                    "region {}: {} CENTER values (2 expected)",
                    r.region,
                    r.center.len()
                ),
            )
        })?;
        regions.push(DetectorRegion {
            region: r.region,
            detector: r.detector,
            ports,
            correlation: r.correlation,
            regname: r.regname,
            center,
        });
    }
    let polarization = match proto::Polarization::try_from(m.polarization) {
        Ok(proto::Polarization::Combined) => Polarization::Combined,
        Ok(proto::Polarization::Split) => Polarization::Split,
        _ => {
            return Err(bad(
                "polarization",
                format!("invalid polarization {}", m.polarization),
            ))
        }
    };
    let header = Header { keywords };
    header.check_dpr_type().map_err(|m| bad("keywords", m))?;
    Ok(ExposureInfo {
        index: i as usize,
        dpr_type: header.dpr_type(),
        start_ns: m.start_ns,
        n_frames: 0,
        n_opdc: 0,
        header,
        layout: Layout {
            regions,
            wavelengths_m: m.wavelengths_m,
            bandwidths_m: m.bandwidths_m,
            nx: m.nx as usize,
            polarization,
        },
        incomplete: None,
    })
}

impl NightLog {
    /// Open a night log: read its summary, its exposure and event messages, and index which
    /// frames and OPDC rows belong to which exposure (without reading the frames).
    pub fn open(path: &Path) -> Result<NightLog, IoError> {
        let mut file =
            File::open(path).map_err(|e| file_error(path, format!("cannot open: {e}")))?;
        let len = file
            .metadata()
            .map_err(|e| file_error(path, e.to_string()))?
            .len();
        let mut summary_error = None;
        let (summary, recovered) = match read_summary(path, &mut file, len) {
            Ok(s) => (s, None),
            Err(e) => match recover_summary(path, &mut file, len) {
                Ok((s, note)) if !s.chunk_indexes.is_empty() => {
                    summary_error = Some(e);
                    (s, Some(note))
                }
                _ => return Err(e),
            },
        };

        let find = |topic: &str, schema: &str| -> Result<u16, IoError> {
            let ch = summary
                .channels
                .values()
                .find(|c| c.topic == topic)
                .ok_or_else(|| {
                    IoError::content(path, topic, None, "channel missing from the night log")
                })?;
            let schema_ok = ch
                .schema
                .as_ref()
                .is_some_and(|s| s.encoding == "protobuf" && s.name == schema);
            if ch.message_encoding != "protobuf" || !schema_ok {
                return Err(IoError::content(
                    path,
                    topic,
                    None,
                    format!(
                        "channel is not protobuf-encoded with schema {schema} (message encoding {:?}, schema {:?})",
                        ch.message_encoding,
                        ch.schema.as_ref().map(|s| (&s.name, &s.encoding))
                    ),
                ));
            }
            Ok(ch.id)
        };
        let channels = ChannelIds {
            frames: find(TOPIC_FRAMES, proto::FRAME)?,
            opdc: find(TOPIC_OPDC, proto::OPDC_ROW)?,
            exposure: find(TOPIC_EXPOSURE, proto::EXPOSURE)?,
            events: find(TOPIC_EVENTS, proto::EVENT)?,
        };

        let mut indexes = summary.chunk_indexes.clone();
        indexes.sort_by_key(|c| c.chunk_start_offset);
        for c in &indexes {
            if c.chunk_start_offset
                .checked_add(c.chunk_length)
                .is_none_or(|end| end > len)
            {
                return Err(IoError::content(
                    path,
                    "MCAP summary",
                    None,
                    format!(
                        "chunk index points past the end of the file (byte {})",
                        c.chunk_start_offset
                    ),
                ));
            }
        }
        let stats_messages = summary.stats.as_ref().map_or(0, |s| s.message_count);
        if indexes.is_empty() && stats_messages > 0 {
            return Err(IoError::content(
                path,
                "MCAP summary",
                None,
                "messages but no chunk index",
            ));
        }

        let mut exposures: Vec<ExposureInfo> = Vec::new();
        let mut spans: Vec<ExposureSpans> = Vec::new();
        let mut by_index: HashMap<u32, usize> = HashMap::new();
        let mut events = Vec::new();
        let mut current: Option<usize> = None;
        let mut buf = Vec::new();
        let chunks: Vec<ChunkLoc> = indexes
            .iter()
            .map(|c| ChunkLoc {
                offset: c.chunk_start_offset,
                length: c.chunk_length,
            })
            .collect();

        for (k, c) in indexes.iter().enumerate() {
            let has = |ch: u16| c.message_index_offsets.contains_key(&ch);
            let walk = c.message_index_offsets.is_empty()
                || has(channels.exposure)
                || has(channels.events);
            if !walk {
                for (ch, topic, is_frames) in [
                    (channels.frames, TOPIC_FRAMES, true),
                    (channels.opdc, TOPIC_OPDC, false),
                ] {
                    let Some(&offset) = c.message_index_offsets.get(&ch) else {
                        continue;
                    };
                    let n = count_from_message_index(&mut file, offset, ch)
                        .map_err(|m| IoError::content(path, topic, None, m))?;
                    if n == 0 {
                        continue;
                    }
                    let Some(e) = current else {
                        return Err(IoError::content(
                            path,
                            topic,
                            None,
                            "messages before the first exposure message",
                        ));
                    };
                    let list = if is_frames {
                        &mut spans[e].frames
                    } else {
                        &mut spans[e].opdc
                    };
                    let first = total(list);
                    list.push(Span {
                        chunk: k,
                        skip: 0,
                        count: n,
                        first,
                    });
                }
                continue;
            }
            // Decompress and look at every message: exposures, events, and the exposure index
            // of every frame and OPDC row.
            let mut seen = [0usize; 2];
            let loc = chunks[k];
            for_each_message(&mut file, path, TOPIC_EXPOSURE, loc, &mut buf, |h, data| {
                if h.channel_id == channels.frames || h.channel_id == channels.opdc {
                    let (topic, slot) = if h.channel_id == channels.frames {
                        (TOPIC_FRAMES, 0)
                    } else {
                        (TOPIC_OPDC, 1)
                    };
                    let tag = proto::ExposureTag::decode(data).map_err(|e| {
                        IoError::content(path, topic, None, format!("undecodable message: {e}"))
                    })?;
                    let e = *by_index.get(&tag.exposure).ok_or_else(|| {
                        IoError::content(
                            path,
                            topic,
                            None,
                            format!("message of unknown exposure {}", tag.exposure),
                        )
                    })?;
                    let list = if slot == 0 {
                        &mut spans[e].frames
                    } else {
                        &mut spans[e].opdc
                    };
                    push_span(list, k, seen[slot]);
                    seen[slot] += 1;
                } else if h.channel_id == channels.exposure {
                    let m = proto::Exposure::decode(data).map_err(|e| {
                        IoError::content(
                            path,
                            TOPIC_EXPOSURE,
                            None,
                            format!("undecodable message: {e}"),
                        )
                    })?;
                    let index = m.index;
                    if by_index.contains_key(&index) {
                        return Err(IoError::content(
                            path,
                            TOPIC_EXPOSURE,
                            None,
                            format!("two exposure messages with index {index}"),
                        ));
                    }
                    let info = exposure_from_proto(path, m)?;
                    by_index.insert(index, exposures.len());
                    current = Some(exposures.len());
                    exposures.push(info);
                    spans.push(ExposureSpans::default());
                } else if h.channel_id == channels.events {
                    let m = proto::Event::decode(data).map_err(|e| {
                        IoError::content(
                            path,
                            TOPIC_EVENTS,
                            None,
                            format!("undecodable message: {e}"),
                        )
                    })?;
                    events.push(NightEvent {
                        time_ns: m.time_ns,
                        kind: m.kind,
                        text: m.text,
                        exposure: m.exposure.map(|x| x as usize),
                    });
                }
                Ok(())
            })?;
        }

        for (info, s) in exposures.iter_mut().zip(&spans) {
            info.n_frames = total(&s.frames);
            info.n_opdc = total(&s.opdc);
        }
        if let (true, Some(e)) = (exposures.is_empty(), summary_error) {
            // Nothing of the night survived whole: the damage is the answer.
            return Err(e);
        }
        if let Some(note) = &recovered {
            // Whole exposures end with their EXPOSURE_END event; the one the log ends in does
            // not, and is kept out of reach with what it lacks.
            for info in exposures.iter_mut() {
                let ended = events
                    .iter()
                    .any(|e| e.kind == EVENT_EXPOSURE_END && e.exposure == Some(info.index));
                if !ended {
                    info.incomplete = Some(format!(
                        "incomplete: {} frames and {} OPDC rows on disk, no EXPOSURE_END ({note})",
                        info.n_frames, info.n_opdc
                    ));
                }
            }
        }
        if let Some(stats) = &summary.stats {
            for (ch, topic, n) in [
                (
                    channels.frames,
                    TOPIC_FRAMES,
                    exposures.iter().map(|e| e.n_frames as u64).sum::<u64>(),
                ),
                (
                    channels.opdc,
                    TOPIC_OPDC,
                    exposures.iter().map(|e| e.n_opdc as u64).sum(),
                ),
                (channels.exposure, TOPIC_EXPOSURE, exposures.len() as u64),
                (channels.events, TOPIC_EVENTS, events.len() as u64),
            ] {
                let expected = stats.channel_message_counts.get(&ch).copied().unwrap_or(0);
                if expected != n {
                    return Err(IoError::content(
                        path,
                        topic,
                        None,
                        format!("the summary counts {expected} messages, the chunks hold {n}"),
                    ));
                }
            }
        }
        Ok(NightLog {
            path: path.to_path_buf(),
            chunks: Arc::new(chunks),
            channels,
            exposures,
            spans,
            events,
        })
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The exposures, in file order.
    pub fn exposures(&self) -> &[ExposureInfo] {
        &self.exposures
    }

    /// The events, in file order.
    pub fn events(&self) -> &[NightEvent] {
        &self.events
    }

    /// Exposure number `i` of [`exposures`](Self::exposures), as a [`Recording`].
    pub fn exposure(&self, i: usize) -> Result<McapRecording, IoError> {
        let info = self.exposures.get(i).ok_or_else(|| {
            file_error(
                &self.path,
                format!(
                    "no exposure {i} (the night log has {})",
                    self.exposures.len()
                ),
            )
        })?;
        if let Some(what) = &info.incomplete {
            return Err(IoError::content(
                &self.path,
                TOPIC_FRAMES,
                None,
                format!("exposure {i} is {what}"),
            ));
        }
        info.layout.validate().map_err(|e| {
            IoError::content(
                &self.path,
                TOPIC_EXPOSURE,
                None,
                format!("exposure {}: {e}", info.index),
            )
        })?;
        let file = File::open(&self.path)
            .map_err(|e| file_error(&self.path, format!("cannot open: {e}")))?;
        Ok(McapRecording {
            path: self.path.clone(),
            file,
            chunks: Arc::clone(&self.chunks),
            channels: self.channels,
            info: info.clone(),
            spans: self.spans[i].clone(),
            npix: info.layout.npix(),
            cache: LoadedChunk::default(),
            buf: Vec::new(),
            frame: proto::Frame::default(),
        })
    }
}

/// The messages of one channel in one chunk, kept between reads.
#[derive(Default)]
struct LoadedChunk {
    key: Option<(usize, u16)>,
    messages: Vec<Vec<u8>>,
}

/// One exposure of a night log; frames are read chunk by chunk.
pub struct McapRecording {
    path: PathBuf,
    file: File,
    chunks: Arc<Vec<ChunkLoc>>,
    channels: ChannelIds,
    info: ExposureInfo,
    spans: ExposureSpans,
    npix: usize,
    cache: LoadedChunk,
    buf: Vec<u8>,
    frame: proto::Frame,
}

impl McapRecording {
    /// What the night log says of this exposure.
    pub fn info(&self) -> &ExposureInfo {
        &self.info
    }

    fn content(&self, channel: &str, column: Option<&str>, message: impl Into<String>) -> IoError {
        IoError::content(&self.path, channel, column, message)
    }

    /// Make `cache` hold the messages of `channel` in chunk `chunk`.
    fn load(&mut self, chunk: usize, channel: u16, topic: &str) -> Result<(), IoError> {
        if self.cache.key == Some((chunk, channel)) {
            return Ok(());
        }
        self.cache.key = None;
        self.cache.messages.clear();
        let loc = *self
            .chunks
            .get(chunk)
            .ok_or_else(|| self.content(topic, None, "bad chunk number"))?;
        let messages = &mut self.cache.messages;
        for_each_message(
            &mut self.file,
            &self.path,
            topic,
            loc,
            &mut self.buf,
            |h, data| {
                if h.channel_id == channel {
                    messages.push(data.to_vec());
                }
                Ok(())
            },
        )?;
        self.cache.key = Some((chunk, channel));
        Ok(())
    }

    /// Visit messages `start..end` (numbers in the exposure) of the frames or OPDC channel.
    fn visit(
        &mut self,
        opdc: bool,
        start: usize,
        end: usize,
        mut f: impl FnMut(usize, &[u8], &mut proto::Frame) -> Result<(), IoError>,
    ) -> Result<(), IoError> {
        let (channel, topic) = if opdc {
            (self.channels.opdc, TOPIC_OPDC)
        } else {
            (self.channels.frames, TOPIC_FRAMES)
        };
        let n_spans = if opdc {
            self.spans.opdc.len()
        } else {
            self.spans.frames.len()
        };
        let mut si = {
            let spans = if opdc {
                &self.spans.opdc
            } else {
                &self.spans.frames
            };
            spans.partition_point(|s| s.first + s.count <= start)
        };
        let mut k = start;
        while k < end && si < n_spans {
            let s = if opdc {
                self.spans.opdc[si]
            } else {
                self.spans.frames[si]
            };
            self.load(s.chunk, channel, topic)?;
            if self.cache.messages.len() < s.skip + s.count {
                return Err(self.content(
                    topic,
                    None,
                    format!(
                        "chunk at byte {} holds {} messages, its index {}",
                        self.chunks[s.chunk].offset,
                        self.cache.messages.len(),
                        s.skip + s.count
                    ),
                ));
            }
            let upto = end.min(s.first + s.count);
            for n in k..upto {
                let data = &self.cache.messages[s.skip + n - s.first];
                f(n, data, &mut self.frame)?;
            }
            k = upto;
            si += 1;
        }
        Ok(())
    }
}

impl Recording for McapRecording {
    fn source(&self) -> String {
        format!("{}#{}", self.path.display(), self.info.index)
    }

    fn header(&self) -> &Header {
        &self.info.header
    }

    fn layout(&self) -> &Layout {
        &self.info.layout
    }

    fn acquisition_start_ns(&self) -> Option<u64> {
        Some(self.info.start_ns)
    }

    fn n_frames(&self) -> usize {
        self.info.n_frames
    }

    fn read_frames(
        &mut self,
        start: usize,
        max: usize,
        block: &mut FrameBlock,
    ) -> Result<usize, IoError> {
        block.clear();
        let end = start.saturating_add(max).min(self.info.n_frames);
        if start >= end {
            return Ok(0);
        }
        let (index, npix, path) = (self.info.index, self.npix, self.path.clone());
        block.time_us.reserve(end - start);
        block.pix.reserve((end - start) * npix);
        self.visit(false, start, end, |n, data, frame| {
            frame.clear();
            frame
                .merge(data)
                .map_err(|e| IoError::content(&path, TOPIC_FRAMES, None, format!("exposure {index} frame {n}: undecodable message: {e}")))?;
            if frame.exposure as usize != index {
                return Err(IoError::content(
                    &path,
                    TOPIC_FRAMES,
                    None,
                    format!("frame {n} of exposure {index} carries exposure {} (messages out of order?)", frame.exposure),
                ));
            }
            if frame.pix.len() != npix {
                return Err(IoError::content(
                    &path,
                    TOPIC_FRAMES,
                    Some("PIX"),
                    format!("exposure {index} frame {n}: {} pixels, the layout has {npix}", frame.pix.len()),
                ));
            }
            block.time_us.push(frame.time_us);
            block.pix.extend_from_slice(&frame.pix);
            Ok(())
        })?;
        if block.len() != end - start {
            return Err(self.content(
                TOPIC_FRAMES,
                None,
                format!("exposure {index}: frames missing from the index"),
            ));
        }
        Ok(block.len())
    }

    fn frame_times(&mut self) -> Result<Vec<i64>, IoError> {
        let (index, path) = (self.info.index, self.path.clone());
        let mut times = Vec::with_capacity(self.info.n_frames);
        self.visit(false, 0, self.info.n_frames, |n, data, _| {
            let t = proto::TimeTag::decode(data).map_err(|e| {
                IoError::content(
                    &path,
                    TOPIC_FRAMES,
                    None,
                    format!("exposure {index} frame {n}: undecodable message: {e}"),
                )
            })?;
            if t.exposure as usize != index {
                return Err(IoError::content(
                    &path,
                    TOPIC_FRAMES,
                    None,
                    format!(
                        "frame {n} of exposure {index} carries exposure {}",
                        t.exposure
                    ),
                ));
            }
            times.push(t.time_us);
            Ok(())
        })?;
        Ok(times)
    }

    fn opdc_len(&mut self) -> Result<usize, IoError> {
        Ok(self.info.n_opdc)
    }

    fn read_opdc(&mut self, start: usize, max: usize) -> Result<Option<Opdc>, IoError> {
        let total = self.info.n_opdc;
        if total == 0 {
            return Ok(None);
        }
        let start = start.min(total);
        let end = start + max.min(total - start);
        let n = end - start;
        let (index, path) = (self.info.index, self.path.clone());
        let mut table = Opdc::default();
        let mut row = proto::OpdcRow::default();
        self.visit(true, start, end, |k, data, _| {
            let bad = |column: Option<&str>, m: String| {
                IoError::content(
                    &path,
                    TOPIC_OPDC,
                    column,
                    format!("exposure {index} row {k}: {m}"),
                )
            };
            row.clear();
            row.merge(data)
                .map_err(|e| bad(None, format!("undecodable message: {e}")))?;
            if row.exposure as usize != index {
                return Err(bad(None, format!("row carries exposure {}", row.exposure)));
            }
            if k == start {
                table.time_us.reserve(n);
                table.state = with(row.state.is_some(), n);
                table.opd = with(!row.opd.is_empty(), n);
                table.piezo_dl_offset = with(!row.piezo_dl_offset.is_empty(), n);
                table.vlti_dl_offset = with(!row.vlti_dl_offset.is_empty(), n);
                table.kalman_opd = with(!row.kalman_opd.is_empty(), n);
                table.kalman_piezo = with(!row.kalman_piezo.is_empty(), n);
                table.steps = with(row.steps.is_some(), n);
                table.baseline_state = with(row.baseline_state.is_some(), n);
                table.sim_u_piezo = with(!row.sim_u_piezo.is_empty(), n);
                table.sim_dl = with(!row.sim_dl.is_empty(), n);
            }
            table.time_us.push(row.time_us);
            scalar(&mut table.state, row.state).map_err(|m| bad(Some("STATE"), m))?;
            scalar(&mut table.steps, row.steps).map_err(|m| bad(Some("STEPS"), m))?;
            scalar(&mut table.baseline_state, row.baseline_state)
                .map_err(|m| bad(Some("BASELINE_STATE"), m))?;
            fixed(&mut table.opd, &row.opd).map_err(|m| bad(Some("OPD"), m))?;
            fixed(&mut table.piezo_dl_offset, &row.piezo_dl_offset)
                .map_err(|m| bad(Some("PIEZO_DL_OFFSET"), m))?;
            fixed(&mut table.vlti_dl_offset, &row.vlti_dl_offset)
                .map_err(|m| bad(Some("VLTI_DL_OFFSET"), m))?;
            fixed(&mut table.kalman_opd, &row.kalman_opd)
                .map_err(|m| bad(Some("KALMAN_OPD"), m))?;
            fixed(&mut table.kalman_piezo, &row.kalman_piezo)
                .map_err(|m| bad(Some("KALMAN_PIEZO"), m))?;
            fixed(&mut table.sim_u_piezo, &row.sim_u_piezo)
                .map_err(|m| bad(Some("SIM_U_PIEZO"), m))?;
            fixed(&mut table.sim_dl, &row.sim_dl).map_err(|m| bad(Some("SIM_DL"), m))?;
            Ok(())
        })?;
        if table.len() != n {
            return Err(self.content(
                TOPIC_OPDC,
                None,
                format!("exposure {index}: rows missing from the index"),
            ));
        }
        Ok(Some(table))
    }
}

/// An empty column of capacity `n` when `present`.
fn with<T>(present: bool, n: usize) -> Option<Vec<T>> {
    present.then(|| Vec::with_capacity(n))
}

/// Append an optional scalar to a column whose presence the first row decided.
fn scalar(column: &mut Option<Vec<i32>>, value: Option<i32>) -> Result<(), String> {
    match (column, value) {
        (Some(c), Some(v)) => {
            c.push(v);
            Ok(())
        }
        (None, None) => Ok(()),
        (Some(_), None) => Err("value missing (the column is present in the first row)".into()),
        (None, Some(_)) => Err("value present (the column is absent from the first row)".into()),
    }
}

/// Append a fixed-width vector to a column whose presence the first row decided.
fn fixed<T: Copy + Default, const N: usize>(
    column: &mut Option<Vec<[T; N]>>,
    value: &[T],
) -> Result<(), String> {
    match column {
        Some(c) => {
            let v: [T; N] = value
                .try_into()
                .map_err(|_| format!("{} values ({N} expected)", value.len()))?;
            c.push(v);
            Ok(())
        }
        None if value.is_empty() => Ok(()),
        None => Err("values present (the column is absent from the first row)".into()),
    }
}

#[cfg(test)]
mod tests {
    use super::proto;
    use prost::Message;
    use prost_types::field_descriptor_proto::Type;
    use prost_types::DescriptorProto;

    /// Walk the wire format of `data` and check every field against the descriptor of
    /// `message`: its number exists and its wire type is the descriptor's (packed for repeated
    /// scalars). Returns the field numbers seen.
    fn check(file: &prost_types::FileDescriptorProto, message: &str, data: &[u8]) -> Vec<i32> {
        let d: &DescriptorProto = file
            .message_type
            .iter()
            .find(|m| m.name() == message)
            .unwrap_or_else(|| panic!("no message {message}"));
        let mut buf = data;
        let mut seen = vec![];
        while !buf.is_empty() {
            let (tag, wire) = prost::encoding::decode_key(&mut buf).expect("key");
            let f = d
                .field
                .iter()
                .find(|f| f.number() == tag as i32)
                .unwrap_or_else(|| panic!("{message}: field {tag} not in the descriptor"));
            let repeated = f.label() == prost_types::field_descriptor_proto::Label::Repeated;
            use prost::encoding::WireType as W;
            let expected = match f.r#type() {
                Type::String | Type::Bytes | Type::Message => W::LengthDelimited,
                _ if repeated => W::LengthDelimited,
                Type::Double | Type::Fixed64 | Type::Sfixed64 => W::SixtyFourBit,
                Type::Float | Type::Fixed32 | Type::Sfixed32 => W::ThirtyTwoBit,
                _ => W::Varint,
            };
            assert_eq!(wire, expected, "{message}.{}: wire type", f.name());
            if f.r#type() == Type::Message {
                let len = prost::encoding::decode_varint(&mut buf).unwrap() as usize;
                let nested = f.type_name().rsplit('.').next().unwrap();
                check(file, nested, &buf[..len]);
                buf = &buf[len..];
            } else {
                prost::encoding::skip_field(wire, tag, &mut buf, Default::default()).unwrap();
            }
            seen.push(tag as i32);
        }
        seen.sort_unstable();
        seen.dedup();
        seen
    }

    #[test]
    fn descriptor_matches_the_structs() {
        let file = proto::file_descriptor();
        let all = |m: &str| -> Vec<i32> {
            let mut v: Vec<i32> = file
                .message_type
                .iter()
                .find(|d| d.name() == m)
                .unwrap()
                .field
                .iter()
                .map(|f| f.number())
                .collect();
            v.sort_unstable();
            v
        };
        let frame = proto::Frame {
            exposure: 3,
            time_us: -5,
            pix: vec![1.0, 2.5],
        };
        assert_eq!(check(&file, "Frame", &frame.encode_to_vec()), all("Frame"));
        let row = proto::OpdcRow {
            exposure: 1,
            time_us: 7,
            state: Some(0),
            opd: vec![1.0; 6],
            piezo_dl_offset: vec![1.0; 4],
            vlti_dl_offset: vec![1.0; 4],
            kalman_opd: vec![1.0; 6],
            kalman_piezo: vec![1.0; 4],
            steps: Some(0),
            baseline_state: Some(-1),
            sim_u_piezo: vec![1.0; 4],
            sim_dl: vec![1.0; 4],
        };
        assert_eq!(
            check(&file, "OpdcRow", &row.encode_to_vec()),
            all("OpdcRow")
        );
        use proto::keyword::Value;
        let mut seen = vec![];
        for v in [
            Value::BoolValue(true),
            Value::IntValue(-3),
            Value::FloatValue(0.5),
            Value::StringValue("x".into()),
        ] {
            let k = proto::Keyword {
                name: "A".into(),
                value: Some(v),
                comment: "c".into(),
            };
            seen.extend(check(&file, "Keyword", &k.encode_to_vec()));
        }
        seen.sort_unstable();
        seen.dedup();
        assert_eq!(seen, all("Keyword"));
        let e = proto::Exposure {
            index: 1,
            start_ns: 2,
            dpr_type: "DARK".into(),
            keywords: vec![proto::Keyword {
                name: "A".into(),
                value: Some(Value::IntValue(1)),
                comment: "".into(),
            }],
            regions: vec![proto::DetectorRegion {
                region: 1,
                detector: 1,
                ports: vec![3, 4],
                correlation: 1,
                regname: "34-A-C".into(),
                center: vec![1.0, 2.0],
            }],
            wavelengths_m: vec![2e-6],
            bandwidths_m: vec![1e-7],
            nx: 1,
            polarization: proto::Polarization::Split as i32,
            sizex: 24,
            sizey: 2,
        };
        assert_eq!(
            check(&file, "Exposure", &e.encode_to_vec()),
            all("Exposure")
        );
        assert_eq!(
            check(&file, "DetectorRegion", &e.regions[0].encode_to_vec()),
            all("DetectorRegion")
        );
        let ev = proto::Event {
            time_ns: 5,
            kind: "STATE".into(),
            text: "t".into(),
            exposure: Some(0),
        };
        assert_eq!(check(&file, "Event", &ev.encode_to_vec()), all("Event"));
        // proto3 optional: unset is absent, zero is present.
        let ev0 = proto::Event {
            exposure: None,
            ..ev.clone()
        };
        assert!(!check(&file, "Event", &ev0.encode_to_vec()).contains(&4));
        // The set round-trips through its own encoding.
        let set = proto::file_descriptor_set();
        assert_eq!(
            prost_types::FileDescriptorSet::decode(&*set.encode_to_vec()).unwrap(),
            set
        );
    }

    #[test]
    fn log_times() {
        assert_eq!(super::log_time(1_000_000, 3), Some(1_003_000));
        assert_eq!(super::log_time(1_000, -1), Some(0));
        assert_eq!(super::log_time(999, -1), None);
    }
}
