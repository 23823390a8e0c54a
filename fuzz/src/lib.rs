//! The invariants the fuzz targets check, one `check_*` function per target. They are those of
//! `proto/tests/decoders.rs` (which has the same checks as proptest properties): every function
//! panics, and so makes libFuzzer report a crash, when a decoder panics, holds more heap than its
//! bound, or returns Ok for input it must refuse (or Err for input it must take).

use nalgebra::Matrix3;
use poe_calib_proto::formats::{self, LoadError};
use poe_calib_proto::lie::Se3;
use poe_calib_proto::model::{PoeModel, MAX_JOINTS};
use poe_calib_proto::wire::{
    self, codec, BatchHeader, Envelope, ReplyEnvelope, SampleRecord, FLAG_SIGMA, KIND_POSE,
    KIND_POSITION,
};
use poe_calib_proto::{MeasurementSet, Sample, Target};
use serde::de::DeserializeOwned;
use serde::Serialize;
use std::fmt::Debug;

// The specification the property tests check too (one copy, in proto/tests/common).
#[path = "../../proto/tests/common/spec.rs"]
mod spec;
use spec::{decode_heap_bound, meter, record_faults};

// Heap metering: the peak of bytes the current thread holds (`spec::meter`).
#[global_allocator]
static METER: meter::Meter = meter::Meter;

// ---------------------------------------------------------------------------------------------
// Control codec

/// Decodes as `T`: bounded heap; an Ok value's canonical encoding is no longer than the input
/// and decodes to itself; the input less its last byte does not decode, nor does the input with
/// a byte appended (the error says "trailing").
fn check_decode<T>(bytes: &[u8]) -> Option<T>
where
    T: Serialize + DeserializeOwned + PartialEq + Debug,
{
    let (r, heap) = meter::peak(|| codec::decode::<T>(bytes));
    assert!(
        heap <= decode_heap_bound(bytes.len()),
        "decoding {} bytes held {heap} bytes of heap",
        bytes.len()
    );
    let v = match r {
        Err(e) => {
            assert!(!e.is_empty());
            return None;
        }
        Ok(v) => v,
    };
    let canonical = codec::encode(&v).expect("a decoded message encodes");
    assert!(
        canonical.len() <= bytes.len(),
        "{v:?}: canonical encoding is longer than the input"
    );
    let back: T = codec::decode(&canonical).expect("a canonical encoding decodes");
    assert_eq!(codec::encode(&back).unwrap(), canonical, "{v:?}");
    assert!(
        codec::decode::<T>(&bytes[..bytes.len() - 1]).is_err(),
        "a strict prefix decoded"
    );
    let mut longer = bytes.to_vec();
    longer.push(0);
    let e = codec::decode::<T>(&longer).expect_err("decoded with a trailing byte");
    assert!(e.contains("trailing"), "{e}");
    Some(v)
}

/// Fuzz target `envelope`: the daemon's decode of a control message (and, from the same bytes,
/// the client's decode of a reply).
pub fn check_envelope(data: &[u8]) {
    check_decode::<Envelope>(data);
    check_decode::<ReplyEnvelope>(data);
}

/// Fuzz target `reply`: the client's decode of a reply. ErrorCodes decode only when known.
pub fn check_reply(data: &[u8]) {
    if let Some(r) = check_decode::<ReplyEnvelope>(data) {
        use poe_calib_proto::wire::{ErrorCode, Reply};
        if let Reply::Error { code, .. } | Reply::BatchRejected { code, .. } = r.body {
            assert_eq!(ErrorCode::try_from(u32::from(code)), Ok(code));
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Batch header and records

/// `BatchHeader`'s size and field offsets, as docs/PROTOCOL.md §3 gives them.
const HEADER: usize = 112;
const TAG_AT: usize = 32;
const ROBOT_AT: usize = 48;

/// `to_sample` against the specification; an Ok sample round-trips through its record.
fn check_record(r: &SampleRecord, index: usize, n: usize) {
    let faults = record_faults(r, n);
    match r.to_sample(index, n) {
        Err(e) => {
            assert!(!faults.is_empty(), "rejected a valid record: {e}");
            assert!(
                faults.contains(&e.field),
                "error names {:?}, faults are {faults:?}",
                e.field
            );
            assert_eq!(e.index, index);
            assert_eq!(
                e.to_string(),
                format!("sample {index}: {}: {}", e.field, e.reason)
            );
        }
        Ok(s) => {
            assert!(
                faults.is_empty(),
                "accepted a record with faults {faults:?}: {r:?}"
            );
            assert_eq!(&s.q[..n], &r.q[..n]);
            assert!(s.q[n..].iter().all(|&x| x == 0.0));
            match s.sigma {
                Some(sg) => {
                    assert!(r.flags & FLAG_SIGMA != 0);
                    assert_eq!([sg.position, sg.rotation], r.sigma);
                    assert!(sg.check().is_ok());
                }
                None => assert_eq!(r.flags & FLAG_SIGMA, 0),
            }
            match s.target {
                Target::Pose(p) => {
                    assert_eq!(r.kind, KIND_POSE);
                    assert_eq!(p.trans.as_slice(), &r.translation[..]);
                    let input = Matrix3::from_row_slice(&r.rotation);
                    assert!(p.rot.iter().all(|x| x.is_finite()));
                    assert!(Se3::orthonormality_error(&p.rot) < 1e-12);
                    assert!(p.rot.determinant() > 0.0);
                    assert!((p.rot - input).amax() < 1e-5, "{input} moved to {}", p.rot);
                }
                Target::Position { position, point } => {
                    assert_eq!(r.kind, KIND_POSITION);
                    assert_eq!(position.as_slice(), &r.translation[..]);
                    assert_eq!(point.as_slice(), &r.point[..]);
                }
                Target::Named { .. } => panic!("the wire decodes no named target"),
            }
            assert_eq!(SampleRecord::from_sample(&s).to_sample(index, n), Ok(s));
        }
    }
}

/// The header's fields at their documented offsets; `robot()` takes exactly plain names.
fn check_header(h: &BatchHeader, bytes: &[u8; HEADER]) {
    let u32_at = |o: usize| u32::from_le_bytes(bytes[o..o + 4].try_into().unwrap());
    assert_eq!(
        (
            h.version,
            h.n_joints,
            h.count,
            h.flags,
            h.robot_len,
            h.reserved
        ),
        (
            u32_at(0),
            u32_at(4),
            u32_at(16),
            u32_at(20),
            u32_at(24),
            u32_at(28)
        )
    );
    assert_eq!(
        h.sequence,
        u64::from_le_bytes(bytes[8..16].try_into().unwrap())
    );
    assert_eq!(&h.tag[..], &bytes[TAG_AT..ROBOT_AT]);
    assert_eq!(&h.robot[..], &bytes[ROBOT_AT..HEADER]);
    let len = h.robot_len as usize;
    let plain = (1..=wire::MAX_ROBOT_NAME).contains(&len)
        && h.robot[..len]
            .iter()
            .all(|b| b.is_ascii_alphanumeric() || *b == b'-' || *b == b'_');
    match h.robot() {
        Ok(name) => {
            assert!(plain, "accepted robot bytes {:?}", &h.robot[..len]);
            assert_eq!(name.as_bytes(), &h.robot[..len]);
        }
        Err(e) => {
            assert!(!plain, "rejected the name {:?}: {e}", &h.robot[..len]);
            assert!(e.contains("robot"), "{e}");
        }
    }
}

/// Fuzz target `sample_record`: a batch as it lies in shared memory, the header (zero-padded
/// when the input is short) then whole records, each decoded with the header's joint count
/// (reduced modulo 20, so that most get past the joint-count check) and with its own.
pub fn check_batch(data: &[u8]) {
    assert_eq!(std::mem::size_of::<BatchHeader>(), HEADER);
    let mut head = [0u8; HEADER];
    let k = data.len().min(HEADER);
    head[..k].copy_from_slice(&data[..k]);
    let h: BatchHeader = bytemuck::pod_read_unaligned(&head);
    check_header(&h, &head);
    for (i, chunk) in data[k..]
        .chunks_exact(std::mem::size_of::<SampleRecord>())
        .enumerate()
    {
        let r: SampleRecord = bytemuck::pod_read_unaligned(chunk);
        check_record(&r, i, h.n_joints as usize % 20);
        check_record(&r, i, h.n_joints as usize);
    }
}

// ---------------------------------------------------------------------------------------------
// JSON loaders

const FILE: &str = "fuzz input.json";

/// An error names the file first; never an I/O error from text.
fn check_error(e: &LoadError) {
    let text = e.to_string();
    assert!(text.starts_with(&format!("{FILE}: ")), "{text:?}");
    match e {
        LoadError::Invalid { field, message, .. } | LoadError::Syntax { field, message, .. } => {
            assert!(!field.is_empty() && !message.is_empty(), "{text}");
        }
        LoadError::Format { .. } => {}
        LoadError::Io { .. } => panic!("an I/O error from text: {text}"),
    }
}

/// An Ok model: finite and valid everywhere, and it reloads from `model_to_json`.
fn check_model(m: &PoeModel) {
    assert!((1..=MAX_JOINTS).contains(&m.joints.len()));
    assert!(m.is_finite());
    assert_eq!(m.validate(), Ok(()));
    for j in &m.joints {
        assert!(j.screw.iter().all(|x| x.is_finite()) && j.offset.is_finite());
        assert!(j.limits.iter().all(|x| x.is_finite()) && j.limits[0] < j.limits[1]);
    }
    assert!(m
        .home
        .rot
        .iter()
        .chain(m.home.trans.iter())
        .all(|x| x.is_finite()));
    assert!(Se3::orthonormality_error(&m.home.rot) < 1e-12 && m.home.rot.determinant() > 0.0);
    let text = formats::model_to_json(m);
    let back = formats::parse_model(&text, FILE)
        .unwrap_or_else(|e| panic!("an accepted model does not reload: {e}\n{text}"));
    assert_eq!(
        (&back.name, &back.length_unit, back.home),
        (&m.name, &m.length_unit, m.home)
    );
    assert_eq!(back.joints.len(), m.joints.len());
    for (a, b) in back.joints.iter().zip(&m.joints) {
        assert_eq!((a.kind, a.offset, a.limits), (b.kind, b.offset, b.limits));
        let scale = b.screw.amax().max(1.0);
        assert!(
            (a.screw - b.screw).amax() <= 1e-12 * scale,
            "{} vs {}",
            a.screw,
            b.screw
        );
    }
}

/// An Ok set: finite, positive sigmas, orthonormal poses, records that decode to the same
/// samples, and it reloads from `measurements_to_json` unchanged.
fn check_measurements(set: &MeasurementSet, expected: Option<usize>) {
    if let Some(s) = &set.sigma {
        assert!(s.check().is_ok());
    }
    if !set.samples.is_empty() {
        assert!((1..=MAX_JOINTS).contains(&set.n_joints));
    }
    if let Some(e) = expected {
        assert_eq!(set.n_joints, e);
    }
    for s in &set.samples {
        assert!(s.q.iter().all(|x| x.is_finite()));
        assert!(s.q[set.n_joints..].iter().all(|&x| x == 0.0));
        if let Some(sg) = &s.sigma {
            assert!(sg.check().is_ok());
        }
        match &s.target {
            Target::Pose(p) => {
                assert!(p.rot.iter().chain(p.trans.iter()).all(|x| x.is_finite()));
                assert!(Se3::orthonormality_error(&p.rot) < 1e-12 && p.rot.determinant() > 0.0);
            }
            Target::Position { position, point } => {
                assert!(position.iter().chain(point.iter()).all(|x| x.is_finite()));
            }
            Target::Named { position, target } => {
                assert!(position.iter().all(|x| x.is_finite()) && *target < set.targets.len());
                // Named targets do not go on the wire.
                continue;
            }
        }
        let r = SampleRecord::from_sample(s);
        assert_eq!(r.to_sample(0, set.n_joints), Ok::<Sample, _>(*s));
    }
    let text = formats::measurements_to_json(set);
    let back = formats::parse_measurements(&text, FILE, expected)
        .unwrap_or_else(|e| panic!("an accepted set does not reload: {e}\n{text}"));
    assert_eq!(&back, set);
}

/// Fuzz target `model_json`: the input as UTF-8 text (lossily), through `parse_model`.
pub fn check_model_json(data: &[u8]) {
    let text = String::from_utf8_lossy(data);
    match formats::parse_model(&text, FILE) {
        Ok(m) => check_model(&m),
        Err(e) => check_error(&e),
    }
}

/// Fuzz target `measurements_json`: the first byte chooses the expected joint count (bit 7 set:
/// none; else its low 5 bits), the rest is the text (lossily UTF-8).
pub fn check_measurements_json(data: &[u8]) {
    let Some((&sel, rest)) = data.split_first() else {
        return;
    };
    let expected = (sel & 0x80 == 0).then_some((sel & 0x1f) as usize);
    let text = String::from_utf8_lossy(rest);
    match formats::parse_measurements(&text, FILE, expected) {
        Ok(set) => check_measurements(&set, expected),
        Err(e) => check_error(&e),
    }
}
