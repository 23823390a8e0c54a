//! Property tests for every decoder of bytes or text that comes from a peer or a file:
//!
//! - the control codec, [`codec::decode`] of [`Envelope`] (client -> daemon) and [`ReplyEnvelope`]
//!   (daemon -> client): random bytes, truncated and extended valid encodings, byte mutations,
//!   and length prefixes claiming up to 2^64 bytes, with the heap the decode holds measured;
//! - the batch payload: [`BatchHeader`] (layout and [`BatchHeader::robot`]) and
//!   [`SampleRecord::to_sample`] with every kind, flag and IEEE 754 class in every field;
//! - the JSON loaders [`formats::parse_model`] and [`formats::parse_measurements`]: arbitrary text
//!   and mutations of valid documents (tokens replaced by NaN-ish or out-of-range numbers, fields
//!   dropped, duplicated or added, truncation);
//! - `Credential::from_str` (credentials given as text).
//!
//! Each property bounds its case count so that the file runs in seconds in a release test build
//! (`cargo test -p poe-calib-proto --release --test decoders`); `docs/FUZZING.md` describes it and
//! the `cargo fuzz` targets that check the same invariants for longer.

use nalgebra::{Matrix3, Vector3};
use poe_calib_proto::formats::{self, LoadError};
use poe_calib_proto::lie::{self, Se3};
use poe_calib_proto::model::{Joint, JointKind, PoeModel, MAX_JOINTS};
use poe_calib_proto::wire::{
    self, codec, BatchHeader, Credential, Envelope, ErrorCode, Reply, ReplyEnvelope, Request,
    RobotStatus, SampleRecord, Status, VersionInfo, FLAG_SIGMA, KIND_POSE, KIND_POSITION,
    MAX_CONTROL_BYTES,
};
use poe_calib_proto::{builtin, MeasurementSet, Sample, Sigma, Target};
use proptest::prelude::*;
use proptest::sample::Index;
use serde::de::DeserializeOwned;
use serde::Serialize;
use serde_json::Value;
use std::f64::consts::PI;
use std::fmt::Debug;

#[path = "common/spec.rs"]
mod spec;
use spec::{decode_heap_bound, meter, orthonormality, record_faults};

// ---------------------------------------------------------------------------------------------
// Heap metering: the peak of bytes allocated and not yet freed by the current thread while a
// closure runs. Each proptest case runs on its test's thread, so parallel tests do not mix.

#[global_allocator]
static METER: meter::Meter = meter::Meter;

// ---------------------------------------------------------------------------------------------
// Shared strategies

/// Cases per property: `default`, or `$PROPTEST_CASES` for every property when set (a longer
/// soak: `PROPTEST_CASES=100000 cargo test -p poe-calib-proto --release --test decoders`).
fn cases(default: u32) -> u32 {
    std::env::var("PROPTEST_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// Floats of every IEEE 754 class, weighted towards the troublesome ones.
fn nasty_f64() -> impl Strategy<Value = f64> {
    prop_oneof![
        3 => -10.0..10.0f64,
        2 => prop::sample::select(vec![
            f64::NAN,
            -f64::NAN,
            f64::from_bits(0x7ff0_0000_0000_0001), // signalling NaN
            f64::from_bits(0xfff8_dead_beef_0001), // NaN with a payload
            f64::INFINITY,
            f64::NEG_INFINITY,
            0.0,
            -0.0,
            5e-324, // smallest denormal
            -5e-324,
            1e-310, // a denormal
            f64::MIN_POSITIVE,
            f64::EPSILON,
            1.0 + f64::EPSILON,
            f64::MAX,
            f64::MIN,
            1e300,
            -1e300,
            1e154, // squares overflow
        ]),
        1 => any::<f64>(),
        1 => any::<u64>().prop_map(f64::from_bits),
    ]
}

/// A rotation (Rodrigues' formula of a vector up to 4 rad long).
fn rotation() -> impl Strategy<Value = Matrix3<f64>> {
    prop::array::uniform3(-2.3..2.3f64).prop_map(|w| lie::so3_exp(&Vector3::from(w)))
}

/// A robot name as `check_robot_name` accepts it.
fn robot_name() -> impl Strategy<Value = String> {
    "[A-Za-z0-9_-]{1,63}"
}

/// A file name for the loaders' error messages.
fn file_name() -> impl Strategy<Value = String> {
    prop_oneof!["[A-Za-z0-9_./-]{1,24}", "\\PC{1,12}"]
}

/// bincode's varint of `v` (see docs/PROTOCOL.md §4).
fn varint(v: u64) -> Vec<u8> {
    match v {
        0..=250 => vec![v as u8],
        251..=0xffff => [&[251u8][..], &(v as u16).to_le_bytes()].concat(),
        0x1_0000..=0xffff_ffff => [&[252u8][..], &(v as u32).to_le_bytes()].concat(),
        _ => [&[253u8][..], &v.to_le_bytes()].concat(),
    }
}

// ---------------------------------------------------------------------------------------------
// Control codec

const LIMIT: usize = MAX_CONTROL_BYTES;
const KIB: usize = 1 << 10;
const MIB: usize = 1 << 20;

/// Decodes `bytes` as `T` and checks what every decode must satisfy: bounded heap, and an Ok
/// value whose (canonical) encoding is no longer than the input and decodes back to itself.
fn check_decode<T>(bytes: &[u8]) -> Result<Result<T, String>, TestCaseError>
where
    T: Serialize + DeserializeOwned + PartialEq + Debug,
{
    let (r, heap) = meter::peak(|| codec::decode::<T>(bytes));
    prop_assert!(
        heap <= decode_heap_bound(bytes.len()),
        "decoding {} bytes held {heap} bytes of heap",
        bytes.len()
    );
    match &r {
        Err(e) => prop_assert!(!e.is_empty(), "an empty error message"),
        Ok(v) => {
            prop_assert!(bytes.len() <= LIMIT);
            let canonical = codec::encode(v).map_err(TestCaseError::fail)?;
            prop_assert!(
                canonical.len() <= bytes.len(),
                "{v:?}: canonical encoding of {} bytes, input of {}",
                canonical.len(),
                bytes.len()
            );
            let back: T = codec::decode(&canonical).map_err(TestCaseError::fail)?;
            prop_assert_eq!(
                codec::encode(&back).map_err(TestCaseError::fail)?,
                canonical
            );
        }
    }
    Ok(r)
}

/// `x == x`: false for values holding a NaN.
#[allow(clippy::eq_op)]
fn reflexive<T: PartialEq>(x: &T) -> bool {
    x == x
}

/// Requests whose shape is stable (the variants that carry a robot credential are left out).
fn request() -> impl Strategy<Value = Request> {
    prop_oneof![
        any::<u32>().prop_map(|pid| Request::Hello { pid }),
        Just(Request::Goodbye),
        Just(Request::Status),
        (any::<String>(), any::<Option<u32>>())
            .prop_map(|(robot, version)| Request::GetModel { robot, version }),
        any::<String>().prop_map(|robot| Request::History { robot }),
        any::<String>().prop_map(|robot| Request::Accuracy { robot }),
    ]
}

fn envelope() -> impl Strategy<Value = Envelope> {
    (any::<u32>(), any::<u64>(), any::<u64>(), request()).prop_map(
        |(version, client, request, body)| Envelope {
            version,
            client,
            request,
            body,
        },
    )
}

/// The wire numbers of every [`ErrorCode`] (they start at 1 and have no gaps).
fn known_codes() -> Vec<u32> {
    let codes: Vec<u32> = (0..1000)
        .filter(|&c| ErrorCode::try_from(c).is_ok())
        .collect();
    assert_eq!(codes, (1..=codes.len() as u32).collect::<Vec<_>>());
    assert!(codes.len() >= 13);
    codes
}

fn error_code() -> impl Strategy<Value = ErrorCode> {
    prop::sample::select(known_codes()).prop_map(|c| ErrorCode::try_from(c).unwrap())
}

fn version_info() -> impl Strategy<Value = VersionInfo> {
    (
        any::<u32>(),
        any::<u64>(),
        any::<u64>(),
        prop::option::of(nasty_f64()),
        any::<bool>(),
        (any::<String>(), prop::option::of(nasty_f64())),
    )
        .prop_map(
            |(version, created_unix, samples, rms_position, current, (reason, check_rms))| {
                VersionInfo {
                    version,
                    created_unix,
                    samples,
                    rms_position,
                    current,
                    reason,
                    check_rms,
                }
            },
        )
}

fn robot_status() -> impl Strategy<Value = RobotStatus> {
    (
        any::<String>(),
        any::<[u64; 4]>(),
        any::<u32>(),
        any::<bool>(),
        (
            any::<String>(),
            prop::option::of(nasty_f64()),
            any::<Option<u64>>(),
        ),
    )
        .prop_map(
            |(name, n, model_version, solving, (state, rms, keep))| RobotStatus {
                name,
                samples: n[0],
                max_samples: n[1],
                model_version,
                solving,
                batches: n[2],
                rejected: n[3],
                damaged_records: n[0] % 3,
                health: wire::Health {
                    state,
                    check_rms: rms,
                    check_max: rms,
                    threshold: rms,
                    checked_version: Some(model_version),
                    last_check: keep.map(wire::iso_utc),
                    checks: n[2],
                },
                policy: wire::Policy {
                    threshold: rms,
                    keep,
                    auto_recalibrate: Some(solving),
                    window: keep,
                    min_samples: None,
                },
            },
        )
}

fn reply() -> impl Strategy<Value = Reply> {
    prop_oneof![
        (any::<u32>(), any::<[u8; 32]>(), any::<[u8; 16]>()).prop_map(|(pid, k, session)| {
            Reply::Welcome {
                pid,
                key: wire::PublicKey(k),
                session,
            }
        }),
        (any::<u64>(), any::<u32>(), any::<u64>(), any::<bool>()).prop_map(
            |(sequence, stored, total, duplicate)| Reply::BatchAck {
                sequence,
                stored,
                total,
                duplicate
            }
        ),
        (any::<u64>(), error_code(), any::<String>()).prop_map(|(sequence, code, message)| {
            Reply::BatchRejected {
                sequence,
                code,
                message,
            }
        }),
        (error_code(), any::<String>()).prop_map(|(code, message)| Reply::Error { code, message }),
        Just(Reply::Done),
        (any::<u32>(), nasty_f64())
            .prop_map(|(iteration, cost)| Reply::Progress { iteration, cost }),
        (any::<u32>(), any::<String>(), any::<String>()).prop_map(|(version, model, report)| {
            Reply::Calibrated {
                version,
                model,
                report,
            }
        }),
        (any::<u32>(), any::<String>())
            .prop_map(|(version, model)| Reply::Model { version, model }),
        prop::collection::vec(version_info(), 0..6)
            .prop_map(|versions| Reply::History { versions }),
        prop::collection::vec(
            (
                any::<u64>(),
                any::<u32>(),
                nasty_f64(),
                prop::option::of(nasty_f64()),
                any::<String>()
            ),
            0..6
        )
        .prop_map(|points| Reply::Accuracy {
            points: points
                .into_iter()
                .map(
                    |(unix, version, rms, rotation_rms, state)| wire::AccuracyPoint {
                        unix,
                        version,
                        count: version % 100,
                        rms,
                        max: rms,
                        mean: rms,
                        rotation_rms,
                        state,
                    }
                )
                .collect()
        }),
        (
            any::<u32>(),
            any::<u32>(),
            prop::collection::vec(robot_status(), 0..4),
            (any::<u64>(), any::<u64>(), any::<u64>()),
        )
            .prop_map(
                |(protocol, clients, robots, (c, q, t))| Reply::Status(Status {
                    protocol,
                    clients,
                    robots,
                    storage: poe_calib_proto::wire::StorageStatus {
                        corrupt_records: c,
                        quarantined_bytes: q,
                        cut_bytes: t,
                        registry_fallback: (c % 2 == 1).then(|| format!("damaged {q}")),
                        orphaned_records: t % 2 == 1,
                        compacted: (q % 3 == 0).then_some([c, t]),
                    },
                })
            ),
    ]
}

fn reply_envelope() -> impl Strategy<Value = ReplyEnvelope> {
    (any::<u32>(), any::<u64>(), reply()).prop_map(|(version, request, body)| ReplyEnvelope {
        version,
        request,
        body,
    })
}

/// A change to a valid encoding.
#[derive(Clone, Debug)]
enum ByteEdit {
    Flip(Index, u8),
    Set(Index, u8),
    Insert(Index, Vec<u8>),
    Delete(Index, usize),
    /// Overwrites from the index on with a varint (a length prefix, a variant index, ...).
    Varint(Index, u64),
}

fn byte_edit() -> impl Strategy<Value = ByteEdit> {
    prop_oneof![
        (any::<Index>(), 1u8..=255).prop_map(|(i, m)| ByteEdit::Flip(i, m)),
        (
            any::<Index>(),
            prop::sample::select(vec![0u8, 1, 2, 250, 251, 252, 253, 254, 255])
        )
            .prop_map(|(i, b)| ByteEdit::Set(i, b)),
        (any::<Index>(), prop::collection::vec(any::<u8>(), 1..12))
            .prop_map(|(i, b)| ByteEdit::Insert(i, b)),
        (any::<Index>(), 1usize..8).prop_map(|(i, n)| ByteEdit::Delete(i, n)),
        (any::<Index>(), huge_len()).prop_map(|(i, v)| ByteEdit::Varint(i, v)),
    ]
}

/// Lengths a hostile peer might claim.
fn huge_len() -> impl Strategy<Value = u64> {
    prop_oneof![
        Just(LIMIT as u64),
        Just(LIMIT as u64 + 1),
        Just(u32::MAX as u64),
        Just(1 << 40),
        Just(0xFFFF_FFFF_FFFF),
        Just(u64::MAX),
        any::<u64>(),
        0u64..(2 * LIMIT as u64),
    ]
}

fn apply(bytes: &[u8], edits: &[ByteEdit]) -> Vec<u8> {
    let mut b = bytes.to_vec();
    for e in edits {
        let at = |i: &Index, n: usize| if n == 0 { 0 } else { i.index(n) };
        match e {
            ByteEdit::Flip(i, m) if !b.is_empty() => {
                let k = at(i, b.len());
                b[k] ^= m;
            }
            ByteEdit::Set(i, v) if !b.is_empty() => {
                let k = at(i, b.len());
                b[k] = *v;
            }
            ByteEdit::Insert(i, x) => {
                let k = at(i, b.len() + 1);
                b.splice(k..k, x.iter().copied());
            }
            ByteEdit::Delete(i, n) if !b.is_empty() => {
                let k = at(i, b.len());
                b.drain(k..(k + n).min(b.len()));
            }
            ByteEdit::Varint(i, v) => {
                let k = at(i, b.len() + 1);
                let x = varint(*v);
                let end = (k + x.len()).min(b.len());
                b.splice(k..end, x);
            }
            _ => {}
        }
    }
    b
}

/// Checks the decode of every strict prefix (all must fail: decoding reads the same bytes as
/// for the whole, then runs out) and of the encoding with bytes appended (trailing bytes).
fn check_prefixes_and_tail<T>(enc: &[u8], tail: &[u8]) -> Result<(), TestCaseError>
where
    T: Serialize + DeserializeOwned + PartialEq + Debug,
{
    for k in 0..enc.len() {
        let r = check_decode::<T>(&enc[..k])?;
        prop_assert!(
            r.is_err(),
            "prefix of {k} of {} bytes decoded: {r:?}",
            enc.len()
        );
    }
    let longer = [enc, tail].concat();
    match check_decode::<T>(&longer)? {
        Err(e) => prop_assert!(e.contains("trailing"), "{e}"),
        Ok(v) => prop_assert!(false, "decoded with {} trailing bytes: {v:?}", tail.len()),
    }
    Ok(())
}

/// `enc` without its last byte (the zero length of a trailing empty string or vector), a length
/// prefix `claim`, then `junk`.
fn with_claim(enc: &[u8], claim: &[u8], junk: &[u8]) -> Vec<u8> {
    assert_eq!(
        enc.last(),
        Some(&0),
        "the encoding must end in an empty field"
    );
    [&enc[..enc.len() - 1], claim, junk].concat()
}

proptest! {
    #![proptest_config(ProptestConfig { cases: cases(4000), ..ProptestConfig::default() })]

    #[test]
    fn envelopes_round_trip_and_reject_every_prefix_and_tail(
        m in envelope(),
        tail in prop::collection::vec(any::<u8>(), 1..8),
    ) {
        let enc = codec::encode(&m).unwrap();
        prop_assert_eq!(check_decode::<Envelope>(&enc)?, Ok(m));
        check_prefixes_and_tail::<Envelope>(&enc, &tail)?;
    }

    #[test]
    fn replies_round_trip_and_reject_every_prefix_and_tail(
        m in reply_envelope(),
        tail in prop::collection::vec(any::<u8>(), 1..8),
    ) {
        let enc = codec::encode(&m).unwrap();
        let back = check_decode::<ReplyEnvelope>(&enc)?.unwrap();
        // NaN != NaN: compare the re-encoding (bit-exact for floats) as well as the values.
        prop_assert_eq!(codec::encode(&back).unwrap(), enc.clone());
        if reflexive(&m) {
            prop_assert_eq!(back, m);
        }
        check_prefixes_and_tail::<ReplyEnvelope>(&enc, &tail)?;
    }

    #[test]
    fn mutated_envelopes_never_panic_or_overallocate(
        m in envelope(),
        edits in prop::collection::vec(byte_edit(), 1..4),
    ) {
        let bytes = apply(&codec::encode(&m).unwrap(), &edits);
        let _ = check_decode::<Envelope>(&bytes)?;
        let _ = check_decode::<ReplyEnvelope>(&bytes)?;
    }

    #[test]
    fn mutated_replies_never_panic_or_overallocate(
        m in reply_envelope(),
        edits in prop::collection::vec(byte_edit(), 1..4),
    ) {
        let bytes = apply(&codec::encode(&m).unwrap(), &edits);
        let _ = check_decode::<ReplyEnvelope>(&bytes)?;
        let _ = check_decode::<Envelope>(&bytes)?;
    }

    #[test]
    fn random_bytes_never_panic_or_overallocate(
        bytes in prop_oneof![
            prop::collection::vec(any::<u8>(), 0..64),
            // Valid-looking heads: version 1, small numbers, then anything.
            prop::collection::vec(prop_oneof![0u8..16, any::<u8>()], 0..256),
        ],
    ) {
        let _ = check_decode::<Envelope>(&bytes)?;
        let _ = check_decode::<ReplyEnvelope>(&bytes)?;
    }

    #[test]
    fn error_codes_decode_only_when_known(code in prop_oneof![0u32..32, any::<u32>()]) {
        let known = known_codes().contains(&code);
        // Reply::Error { code: Malformed, message: "x" } ends in [1 (code), 1, b'x'].
        let base = codec::encode(&ReplyEnvelope {
            version: 1,
            request: 9,
            body: Reply::Error { code: ErrorCode::Malformed, message: "x".into() },
        })
        .unwrap();
        let bytes = [&base[..base.len() - 3], &varint(code as u64), &[1, b'x']].concat();
        match check_decode::<ReplyEnvelope>(&bytes)? {
            Ok(ReplyEnvelope { body: Reply::Error { code: c, message }, .. }) => {
                prop_assert!(known, "code {code} decoded");
                prop_assert_eq!(u32::from(c), code);
                prop_assert_eq!(message, "x");
            }
            Ok(other) => prop_assert!(false, "decoded as {other:?}"),
            Err(e) => {
                prop_assert!(!known, "code {code}: {e}");
                prop_assert!(e.contains(&format!("unknown error code {code}")), "{e}");
            }
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: cases(1000), ..ProptestConfig::default() })]

    /// A length prefix beyond the input is an error whatever it claims. Beyond the limit, a
    /// string's claim is refused before anything is allocated; within it, at most the claim is.
    #[test]
    fn length_prefixes_beyond_the_input_are_refused_with_bounded_heap(
        which in 0usize..6,
        claim in huge_len(),
        junk in prop::collection::vec(any::<u8>(), 0..32),
    ) {
        prop_assume!(claim > junk.len() as u64);
        let env = |body| {
            codec::encode(&Envelope { version: 1, client: 3, request: 4, body }).unwrap()
        };
        let rep = |body| codec::encode(&ReplyEnvelope { version: 1, request: 4, body }).unwrap();
        // (encoding ending in the empty field, whether the field is a string, is an envelope)
        let (enc, string, is_env) = match which {
            0 => (env(Request::History { robot: String::new() }), true, true),
            1 => {
                let body = Reply::Error { code: ErrorCode::Limit, message: String::new() };
                (rep(body), true, false)
            }
            2 => (rep(Reply::Model { version: 2, model: String::new() }), true, false),
            3 => (rep(Reply::History { versions: vec![] }), false, false),
            4 => {
                let body = Reply::Status(Status {
                    protocol: 1,
                    clients: 0,
                    robots: vec![],
                    storage: Default::default(),
                });
                (rep(body), false, false)
            }
            _ => {
                let body = Reply::BatchRejected {
                    sequence: 1,
                    code: ErrorCode::Limit,
                    message: String::new(),
                };
                (rep(body), true, false)
            }
        };
        let bytes = with_claim(&enc, &varint(claim), &junk);
        let (r, heap) = if is_env {
            let (r, h) = meter::peak(|| codec::decode::<Envelope>(&bytes));
            (r.map(|_| ()), h)
        } else {
            let (r, h) = meter::peak(|| codec::decode::<ReplyEnvelope>(&bytes));
            (r.map(|_| ()), h)
        };
        prop_assert!(r.is_err(), "a claim of {claim} over {} bytes decoded", junk.len());
        let bound = if string {
            if claim > LIMIT as u64 { 64 * KIB } else { claim as usize + 64 * KIB }
        } else {
            // serde pre-allocates at most 1 MiB of a sequence, whatever the claim.
            MIB + 64 * KIB
        };
        prop_assert!(heap <= bound, "claim {claim}: {heap} bytes of heap, bound {bound}");
        if string && claim > LIMIT as u64 {
            prop_assert!(r.unwrap_err().contains("Limit"));
        }
    }
}

#[test]
fn regression_string_length_prefix_0xffff_ffff_ffff() {
    // Envelope { version 1, client 42, request 7, GetModel { robot: "r1", version: None } }, as
    // docs/PROTOCOL.md spells it, then with the robot's length claiming 0xFFFF_FFFF_FFFF bytes.
    let good = [1, 42, 7, 4, 2, b'r', b'1', 0];
    assert_eq!(
        codec::decode::<Envelope>(&good).unwrap().body,
        Request::GetModel {
            robot: "r1".into(),
            version: None
        }
    );
    let bad = [
        1, 42, 7, 4, 253, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0, 0, b'r', b'1', 0,
    ];
    let (r, heap) = meter::peak(|| codec::decode::<Envelope>(&bad));
    let e = r.unwrap_err();
    assert!(e.contains("LimitExceeded"), "{e}");
    assert!(heap < 64 * KIB, "{heap}");
    // The same for u64::MAX, for a u128 marker (254) and for the 255 marker.
    for claim in [
        &[253, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff][..],
        &[254; 17][..],
        &[255][..],
    ] {
        let bytes = [&[1, 42, 7, 4][..], claim, &b"r1\0"[..]].concat();
        let (r, heap) = meter::peak(|| codec::decode::<Envelope>(&bytes));
        assert!(r.is_err(), "{claim:?}");
        assert!(heap < 64 * KIB, "{claim:?}: {heap}");
    }
}

#[test]
fn regression_vector_length_prefix_0xffff_ffff_ffff() {
    // ReplyEnvelope { version 1, request 0, History { versions: [] } } with the vector claiming
    // 0xFFFF_FFFF_FFFF elements of 80 bytes, then one real element.
    let empty = codec::encode(&ReplyEnvelope {
        version: 1,
        request: 0,
        body: Reply::History { versions: vec![] },
    })
    .unwrap();
    let one = [1u8, 2, 3, 0, 1, 0, 0];
    let bytes = with_claim(&empty, &varint(0xFFFF_FFFF_FFFF), &one);
    let (r, heap) = meter::peak(|| codec::decode::<ReplyEnvelope>(&bytes));
    assert!(r.is_err());
    assert!(heap <= MIB + 64 * KIB, "{heap}");
    // With the true count it decodes.
    let bytes = with_claim(&empty, &[1], &one);
    assert_eq!(
        codec::decode::<ReplyEnvelope>(&bytes).unwrap().body,
        Reply::History {
            versions: vec![VersionInfo {
                version: 1,
                created_unix: 2,
                samples: 3,
                rms_position: None,
                current: true,
                reason: String::new(),
                check_rms: None,
            }]
        }
    );
}

fn model_reply(n: usize) -> ReplyEnvelope {
    ReplyEnvelope {
        version: 1,
        request: 1,
        body: Reply::Model {
            version: 1,
            model: "m".repeat(n),
        },
    }
}

/// Bytes of a `model_reply` besides its string: version, request, variant and version (one
/// byte each), then the string's length (252 marker + u32).
const MODEL_REPLY_OVERHEAD: usize = 4 + 5;

#[test]
fn messages_over_the_limit_are_refused_both_ways() {
    let m = model_reply(LIMIT - MODEL_REPLY_OVERHEAD + 1);
    let e = codec::encode(&m).unwrap_err();
    assert!(e.contains("limit"), "{e}");
    // A message one byte over the limit is refused before anything is read.
    let over = vec![0u8; LIMIT + 1];
    let (r, heap) = meter::peak(|| codec::decode::<ReplyEnvelope>(&over));
    assert!(r.unwrap_err().contains("exceeds"));
    assert!(heap < 64 * KIB, "{heap}");
    // Big messages do decode: a 4 MB model (bincode's limit counts the decoded size, 28 bytes
    // of header here, so this is about the largest it lets through).
    let m = model_reply(LIMIT - 28);
    let enc = codec::encode(&m).unwrap();
    let (r, heap) = meter::peak(|| codec::decode::<ReplyEnvelope>(&enc));
    assert_eq!(r.unwrap(), m);
    assert!(heap <= decode_heap_bound(enc.len()), "{heap}");
}

/// What `codec::encode` accepts, `codec::decode` accepts. bincode's limit in `decode` counts
/// *decoded* bytes (8 for every `u64` and length, 4 for every `u32` and variant index, whatever
/// their varint length), so without a check in `encode` a peer would refuse messages that were
/// sent: `Reply::Model`s whose string is 9 and 27 bytes shorter than the limit, and a
/// `Reply::History` of 200,000 versions (7 bytes each on the wire, 31 decoded). `encode` now
/// refuses those, saying so, and the daemon answers with a `Limit` error instead.
#[test]
fn regression_every_message_encode_accepts_decodes() {
    let versions = vec![
        VersionInfo {
            version: 0,
            created_unix: 0,
            samples: 0,
            rms_position: None,
            current: false,
            reason: String::new(),
            check_rms: None,
        };
        200_000
    ];
    let history = ReplyEnvelope {
        version: 1,
        request: 1,
        body: Reply::History { versions },
    };
    let cases = [
        (
            "a model of the limit",
            model_reply(LIMIT - MODEL_REPLY_OVERHEAD),
        ),
        ("a model 27 bytes short of it", model_reply(LIMIT - 28 + 1)),
        ("a model that fits", model_reply(LIMIT - 28)),
        ("200,000 versions", history),
    ];
    let mut refused = 0;
    for (what, m) in cases {
        match codec::encode(&m) {
            Ok(enc) => assert_eq!(
                codec::decode::<ReplyEnvelope>(&enc).map(|_| ()),
                Ok(()),
                "{what}: {} bytes encode but do not decode",
                enc.len()
            ),
            Err(e) => {
                assert!(
                    e.contains("does not decode within") || e.contains("exceeds"),
                    "{what}: {e}"
                );
                refused += 1;
            }
        }
    }
    assert_eq!(refused, 3, "exactly the three that do not fit are refused");
}

#[test]
fn worst_case_decode_heap_stays_within_the_bound() {
    // As many minimal `VersionInfo`s (7 bytes each on the wire, 80 in memory) as the decoder
    // takes: the largest in-memory expansion a control message has.
    let empty = codec::encode(&ReplyEnvelope {
        version: 1,
        request: 0,
        body: Reply::History { versions: vec![] },
    })
    .unwrap();
    let history = |n: usize| {
        let body: Vec<u8> = std::iter::repeat_n([0u8; 7], n).flatten().collect();
        with_claim(&empty, &varint(n as u64), &body)
    };
    let (mut lo, mut hi) = (1usize, LIMIT / 7);
    while hi - lo > 1 {
        let mid = (lo + hi) / 2;
        match codec::decode::<ReplyEnvelope>(&history(mid)) {
            Ok(_) => lo = mid,
            Err(_) => hi = mid,
        }
    }
    assert!(lo >= 100_000, "only {lo} versions decode");
    let bytes = history(lo);
    let (r, heap) = meter::peak(|| codec::decode::<ReplyEnvelope>(&bytes));
    match r.unwrap().body {
        Reply::History { versions } => assert_eq!(versions.len(), lo),
        other => panic!("{other:?}"),
    }
    assert!(
        heap <= decode_heap_bound(bytes.len()),
        "{heap} bytes for {}",
        bytes.len()
    );
}

// ---------------------------------------------------------------------------------------------
// Batch header and sample records

/// A record from a random valid sample, with some fields then overwritten.
#[derive(Clone, Debug)]
enum RecordEdit {
    F64(Index, f64),
    Kind(u32),
    Flags(u32),
    /// Negates a row of the rotation: still orthonormal, but a reflection.
    Reflect(Index),
    /// Adds noise of this size to every rotation entry: about the tolerance, either side.
    Skew(f64, [f64; 9]),
}

fn record_edit() -> impl Strategy<Value = RecordEdit> {
    prop_oneof![
        4 => (any::<Index>(), nasty_f64()).prop_map(|(i, x)| RecordEdit::F64(i, x)),
        1 => prop_oneof![Just(0u32), Just(1), Just(2), Just(3), any::<u32>()]
            .prop_map(RecordEdit::Kind),
        1 => prop_oneof![
            Just(0u32),
            Just(FLAG_SIGMA),
            (0u32..32).prop_map(|b| 1 << b),
            (1u32..32).prop_map(|b| FLAG_SIGMA | 1 << b),
            any::<u32>(),
        ]
        .prop_map(RecordEdit::Flags),
        1 => any::<Index>().prop_map(RecordEdit::Reflect),
        2 => (
            prop::sample::select(vec![3e-7, 1e-6, 2e-6, 1e-5]),
            prop::array::uniform9(-1.0..1.0f64),
        )
            .prop_map(|(e, j)| RecordEdit::Skew(e, j)),
    ]
}

/// A valid sample with `n` joints; a pose's rotation is off orthonormal by at most 4e-7.
fn valid_record(n: usize) -> impl Strategy<Value = SampleRecord> {
    (
        prop::collection::vec(-7.0..7.0f64, n),
        any::<bool>(),
        rotation(),
        prop::sample::select(vec![0.0, 1e-12, 1e-9, 1e-8, 1e-7]),
        prop::array::uniform9(-1.0..1.0f64),
        prop::array::uniform3(-2e3..2e3f64),
        prop::array::uniform3(-2e2..2e2f64),
        prop::option::of((1e-6..1e2f64, 1e-8..1.0f64)),
    )
        .prop_map(|(q, pose, rot, noise, jitter, t, p, sigma)| {
            let mut r = SampleRecord::default();
            r.q[..q.len()].copy_from_slice(&q);
            if pose {
                r.kind = KIND_POSE;
                for i in 0..3 {
                    for j in 0..3 {
                        r.rotation[3 * i + j] = rot[(i, j)] + noise * jitter[3 * i + j];
                    }
                }
            } else {
                r.kind = KIND_POSITION;
                r.point = p;
            }
            r.translation = t;
            if let Some((a, b)) = sigma {
                r.flags = FLAG_SIGMA;
                r.sigma = [a, b];
            }
            r
        })
}

fn f64_slot(r: &mut SampleRecord, k: usize) -> &mut f64 {
    match k {
        0..16 => &mut r.q[k],
        16..25 => &mut r.rotation[k - 16],
        25..28 => &mut r.translation[k - 25],
        28..31 => &mut r.point[k - 28],
        _ => &mut r.sigma[k - 31],
    }
}

/// Records of every sort, with the joint count to decode them with.
fn record_case() -> impl Strategy<Value = (SampleRecord, usize)> {
    prop_oneof![
        // Valid, then edited.
        4 => (0usize..=MAX_JOINTS).prop_flat_map(|n| (
            valid_record(n),
            prop::collection::vec(record_edit(), 0..4),
            prop_oneof![8 => Just(n), 1 => 0usize..=20, 1 => any::<usize>()],
        ))
        .prop_map(|(mut r, edits, n)| {
            for e in edits {
                match e {
                    RecordEdit::F64(i, x) => *f64_slot(&mut r, i.index(33)) = x,
                    RecordEdit::Kind(k) => r.kind = k,
                    RecordEdit::Flags(f) => r.flags = f,
                    RecordEdit::Reflect(i) => {
                        let k = i.index(3);
                        for x in &mut r.rotation[3 * k..3 * k + 3] {
                            *x = -*x;
                        }
                    }
                    RecordEdit::Skew(e, j) => {
                        for (x, d) in r.rotation.iter_mut().zip(j) {
                            *x += e * d;
                        }
                    }
                }
            }
            (r, n)
        }),
        // Raw bytes.
        1 => (
            prop::collection::vec(any::<u8>(), 272),
            prop_oneof![0usize..=20, any::<usize>()],
        )
            .prop_map(|(b, n)| (bytemuck::pod_read_unaligned::<SampleRecord>(&b), n)),
        // Every float nasty.
        1 => (
            prop::collection::vec(nasty_f64(), 33),
            prop_oneof![Just(KIND_POSE), Just(KIND_POSITION), any::<u32>()],
            prop_oneof![Just(0u32), Just(FLAG_SIGMA), any::<u32>()],
            0usize..=MAX_JOINTS,
        )
            .prop_map(|(xs, kind, flags, n)| {
                let mut r = SampleRecord { kind, flags, ..Default::default() };
                for (k, x) in xs.into_iter().enumerate() {
                    *f64_slot(&mut r, k) = x;
                }
                (r, n)
            }),
    ]
}

/// Checks `to_sample` against the specification; returns the sample when valid.
fn check_record(r: &SampleRecord, index: usize, n: usize) -> Result<Option<Sample>, TestCaseError> {
    let faults = record_faults(r, n);
    match r.to_sample(index, n) {
        Err(e) => {
            prop_assert!(!faults.is_empty(), "rejected a valid record: {e}");
            prop_assert!(
                faults.contains(&e.field),
                "error names {:?}, faults are {faults:?}",
                e.field
            );
            prop_assert_eq!(e.index, index);
            prop_assert_eq!(
                e.to_string(),
                format!("sample {index}: {}: {}", e.field, e.reason)
            );
            Ok(None)
        }
        Ok(s) => {
            prop_assert!(
                faults.is_empty(),
                "accepted a record with faults {faults:?}: {r:?}"
            );
            prop_assert_eq!(&s.q[..n], &r.q[..n]);
            prop_assert!(s.q[n..].iter().all(|&x| x == 0.0));
            prop_assert!(s.q.iter().all(|x| x.is_finite()));
            if r.flags & FLAG_SIGMA != 0 {
                let sg = s.sigma.unwrap();
                prop_assert_eq!([sg.position, sg.rotation], r.sigma);
                prop_assert!(sg.position > 0.0 && sg.rotation > 0.0 && sg.check().is_ok());
            } else {
                prop_assert_eq!(s.sigma, None);
            }
            match s.target {
                Target::Pose(p) => {
                    prop_assert_eq!(r.kind, KIND_POSE);
                    prop_assert_eq!(p.trans.as_slice(), &r.translation[..]);
                    let input = Matrix3::from_row_slice(&r.rotation);
                    prop_assert!(p.rot.iter().all(|x| x.is_finite()));
                    prop_assert!(
                        Se3::orthonormality_error(&p.rot) < 1e-12 && p.rot.determinant() > 0.0
                    );
                    prop_assert!(
                        (p.rot - input).amax() < 1e-5,
                        "{} moved to {}",
                        input,
                        p.rot
                    );
                    if orthonormality(&input) < 1e-15 {
                        prop_assert_eq!(p.rot, input, "an orthonormal rotation is kept as it is");
                    }
                }
                Target::Position { position, point } => {
                    prop_assert_eq!(r.kind, KIND_POSITION);
                    prop_assert_eq!(position.as_slice(), &r.translation[..]);
                    prop_assert_eq!(point.as_slice(), &r.point[..]);
                }
                Target::Named { .. } => prop_assert!(false, "the wire decodes no named target"),
            }
            // Round trip through the record.
            let again = SampleRecord::from_sample(&s);
            prop_assert_eq!(again.to_sample(index, n), Ok(s));
            Ok(Some(s))
        }
    }
}

/// `BatchHeader`'s size and the offsets of its fields, as docs/PROTOCOL.md §3 gives them.
const HEADER: usize = 112;
const TAG_AT: usize = 32;
const ROBOT_AT: usize = 48;

/// What the daemon does with a batch's shared memory: the header, then every record.
fn check_batch_bytes(bytes: &[u8]) -> Result<(), TestCaseError> {
    prop_assert_eq!(std::mem::size_of::<BatchHeader>(), HEADER);
    let rsize = std::mem::size_of::<SampleRecord>();
    let mut head = [0u8; HEADER];
    let k = bytes.len().min(HEADER);
    head[..k].copy_from_slice(&bytes[..k]);
    let h: BatchHeader = bytemuck::pod_read_unaligned(&head);
    check_header(&h, &head)?;
    for (i, chunk) in bytes[k..].chunks_exact(rsize).enumerate() {
        let r: SampleRecord = bytemuck::pod_read_unaligned(chunk);
        check_record(&r, i, h.n_joints as usize)?;
    }
    Ok(())
}

/// The header's fields sit where docs/PROTOCOL.md §3 says, and `robot()` accepts exactly a
/// plain name of 1-63 bytes.
fn check_header(h: &BatchHeader, bytes: &[u8; HEADER]) -> Result<(), TestCaseError> {
    let u32_at = |o: usize| u32::from_le_bytes(bytes[o..o + 4].try_into().unwrap());
    prop_assert_eq!(h.version, u32_at(0));
    prop_assert_eq!(h.n_joints, u32_at(4));
    prop_assert_eq!(
        h.sequence,
        u64::from_le_bytes(bytes[8..16].try_into().unwrap())
    );
    prop_assert_eq!(h.count, u32_at(16));
    prop_assert_eq!(h.flags, u32_at(20));
    prop_assert_eq!(h.robot_len, u32_at(24));
    prop_assert_eq!(h.reserved, u32_at(28));
    prop_assert_eq!(&h.tag[..], &bytes[TAG_AT..ROBOT_AT]);
    prop_assert_eq!(&h.robot[..], &bytes[ROBOT_AT..HEADER]);
    let len = h.robot_len as usize;
    let plain = (1..=wire::MAX_ROBOT_NAME).contains(&len)
        && h.robot[..len]
            .iter()
            .all(|b| b.is_ascii_alphanumeric() || *b == b'-' || *b == b'_');
    match h.robot() {
        Ok(name) => {
            prop_assert!(plain, "accepted robot bytes {:?}", &h.robot[..len.min(64)]);
            prop_assert_eq!(name.as_bytes(), &h.robot[..len]);
            prop_assert!(wire::check_robot_name(name).is_ok());
        }
        Err(e) => {
            prop_assert!(!plain, "rejected the name {:?}: {e}", &h.robot[..len]);
            prop_assert!(e.contains("robot"), "{e}");
        }
    }
    Ok(())
}

fn header_bytes() -> impl Strategy<Value = [u8; HEADER]> {
    (
        prop::collection::vec(any::<u8>(), HEADER),
        prop_oneof![
            2 => prop::sample::select(vec![0u32, 1, 2, 62, 63, 64, 65]),
            2 => 0u32..=65,
            1 => any::<u32>(),
        ],
        prop::collection::vec(prop::sample::select(b"azAZ09-_".to_vec()), 64),
        // A few bytes that are not a plain name's (non-ASCII, UTF-8 or not, and ASCII others).
        prop::collection::vec(
            (
                any::<Index>(),
                prop_oneof![
                    Just(0u8),
                    Just(b'/'),
                    Just(b' '),
                    Just(0x80),
                    Just(0xc3), // with 0xa9 below: "é"
                    Just(0xff),
                    any::<u8>(),
                ],
            ),
            0..3,
        ),
    )
        .prop_map(|(raw, len, name, odd)| {
            let mut b = [0u8; HEADER];
            b.copy_from_slice(&raw);
            b[24..28].copy_from_slice(&len.to_le_bytes());
            b[ROBOT_AT..].copy_from_slice(&name);
            for (i, x) in odd {
                // Mostly inside the name's length, where it matters.
                let k = i.index((len as usize).clamp(1, 64));
                b[ROBOT_AT + k] = x;
                if x == 0xc3 && k < 63 {
                    b[ROBOT_AT + k + 1] = 0xa9;
                }
            }
            b
        })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: cases(20000), ..ProptestConfig::default() })]

    #[test]
    fn records_decode_exactly_the_valid_ones((r, n) in record_case(), index in any::<usize>()) {
        check_record(&r, index, n)?;
    }

    #[test]
    fn valid_records_decode_and_round_trip(
        (r, n) in (0usize..=MAX_JOINTS).prop_flat_map(|n| (valid_record(n), Just(n))),
    ) {
        // Noise of at most 1e-7 per entry keeps every generated rotation within tolerance.
        prop_assert!(check_record(&r, 0, n)?.is_some(), "{r:?}");
    }

    #[test]
    fn headers_decode_at_the_documented_offsets(b in header_bytes()) {
        let h: BatchHeader = bytemuck::pod_read_unaligned(&b);
        check_header(&h, &b)?;
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: cases(4000), ..ProptestConfig::default() })]

    #[test]
    fn headers_built_for_a_robot_name_it(
        name in robot_name(),
        n in 0usize..=MAX_JOINTS,
        seq in any::<u64>(),
        count in 0usize..=wire::MAX_BATCH_SAMPLES,
    ) {
        let h = BatchHeader::new(&name, n, seq, count);
        prop_assert_eq!(h.robot(), Ok(name.as_str()));
        prop_assert_eq!(h.tag, [0; 16]);
        prop_assert_eq!(
            (h.version, h.n_joints as usize, h.sequence, h.count as usize, h.flags, h.reserved),
            (wire::PROTOCOL_VERSION, n, seq, count, 0, 0)
        );
        prop_assert!(h.robot[name.len()..].iter().all(|&b| b == 0), "zero-padded");
    }

    #[test]
    fn batch_shared_memory_never_panics(
        bytes in prop::collection::vec(any::<u8>(), 0..(HEADER + 3 * 272)),
        n in 0u32..=20,
    ) {
        let mut bytes = bytes;
        if bytes.len() >= 8 {
            // Mostly sensible joint counts, so that records get past the n_joints check.
            bytes[4..8].copy_from_slice(&n.to_le_bytes());
        }
        check_batch_bytes(&bytes)?;
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: cases(2000), ..ProptestConfig::default() })]

    /// `Credential`'s text form (command line, environment, files): exactly 32 hexadecimal
    /// digits, surrounding white space ignored; it round-trips through `Display`.
    #[test]
    fn credentials_parse_exactly_32_hex_digits(
        text in prop_oneof![
            "[0-9a-fA-F]{30,34}",
            "\\s{0,2}[0-9a-fA-F]{32}\\s{0,2}",
            "[0-9a-fA-F]{0,31}[g-zG-Z+ é-][0-9a-fA-F]{0,31}",
            any::<String>(),
        ],
        bytes in any::<[u8; 16]>(),
    ) {
        let digits = text.trim();
        let valid = digits.len() == 32 && digits.bytes().all(|b| b.is_ascii_hexdigit());
        match text.parse::<Credential>() {
            Ok(c) => {
                prop_assert!(valid, "{text:?} parsed");
                prop_assert_eq!(c.to_string(), digits.to_ascii_lowercase());
            }
            Err(e) => prop_assert!(!valid && !e.is_empty(), "{text:?}: {e}"),
        }
        let c = Credential(bytes);
        prop_assert_eq!(c.to_string().parse::<Credential>(), Ok(c));
        prop_assert!(!format!("{c:?}").contains(&c.to_string()), "Debug shows the secret");
    }
}

#[test]
fn regression_records_name_their_fields() {
    let ok = SampleRecord::from_sample(&Sample::new(
        &[0.1, 0.2, 0.3],
        Target::Pose(Se3::IDENTITY),
        Some(Sigma::default()),
    ));
    let field = |r: SampleRecord, n: usize| r.to_sample(5, n).map(|_| ()).map_err(|e| e.field);
    assert_eq!(field(ok, 3), Ok(()));
    // Entries at and past n_joints are ignored, whatever they hold.
    let mut r = ok;
    r.q[3] = f64::NAN;
    assert_eq!(field(r, 3), Ok(()));
    assert_eq!(field(r, 4), Err("q[3]".into()));
    assert_eq!(field(ok, 17), Err("n_joints".into()));
    assert_eq!(field(ok, usize::MAX), Err("n_joints".into()));
    let mut r = ok;
    r.flags = 2;
    assert_eq!(field(r, 3), Err("flags".into()));
    let mut r = ok;
    r.sigma[1] = -0.0;
    assert_eq!(field(r, 3), Err("sigma".into()));
    r.sigma[1] = f64::INFINITY;
    assert_eq!(field(r, 3), Err("sigma[1]".into()));
    let mut r = ok;
    r.rotation = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, -1.0]; // a reflection
    assert_eq!(field(r, 3), Err("rotation".into()));
    r.rotation = [1e154; 9]; // R^T R would overflow: out of range first
    assert_eq!(field(r, 3), Err("rotation[0]".into()));
    r.rotation = [5e-324; 9]; // denormals, far from orthonormal
    assert_eq!(field(r, 3), Err("rotation".into()));
    let mut r = ok;
    r.translation[2] = f64::NEG_INFINITY;
    assert_eq!(field(r, 3), Err("translation[2]".into()));
    // A position sample ignores the rotation, but not its point.
    let mut r = ok;
    r.kind = KIND_POSITION;
    r.rotation = [f64::NAN; 9];
    assert_eq!(field(r, 3), Ok(()));
    r.point[0] = f64::NAN;
    assert_eq!(field(r, 3), Err("point[0]".into()));
    let mut r = ok;
    r.kind = 0;
    assert_eq!(field(r, 3), Err("kind".into()));
}

// ---------------------------------------------------------------------------------------------
// JSON loaders

/// A valid model: 1-16 joints of every kind, default or own limits, any home pose.
fn model() -> impl Strategy<Value = PoeModel> {
    let limits = prop_oneof![
        Just([-PI, PI]),
        Just([0.0, 200.0]),
        (-50.0..50.0f64, 1e-3..50.0f64).prop_map(|(lo, w)| [lo, lo + w]),
    ];
    let offset = prop_oneof![Just(0.0), -1.0..1.0f64];
    let axis = prop::array::uniform3(-2.0..2.0f64)
        .prop_filter("an axis", |w| Vector3::from(*w).norm() > 0.1);
    let joint = (
        0u8..3,
        axis,
        prop::array::uniform3(-1e3..1e3f64),
        limits,
        offset,
    )
        .prop_map(|(kind, w, p, limits, offset)| {
            let w = Vector3::from(w);
            let p = Vector3::from(p);
            let mut j = match kind {
                0 => Joint::revolute(w, p),
                1 => Joint::prismatic([p.x, p.y, p.z + 1.0], limits),
                _ => Joint {
                    kind: JointKind::Helical,
                    screw: lie::twist(&w, &p),
                    offset: 0.0,
                    limits,
                    name: None,
                },
            };
            j.offset = offset;
            j.limits = limits;
            j.project();
            j
        });
    (
        "\\PC{0,16}",
        prop_oneof![Just("mm".to_string()), "\\PC{0,4}"],
        prop::collection::vec(joint, 1..=MAX_JOINTS),
        rotation(),
        prop::array::uniform3(-1e3..1e3f64),
    )
        .prop_map(|(name, unit, joints, rot, t)| {
            PoeModel::new(name, unit, joints, Se3::new(rot, Vector3::from(t))).unwrap()
        })
}

/// Checks everything an Ok model must satisfy, including that it survives being written and
/// read again (the daemon stores every model it accepts as `poe-model/1`).
fn check_model(m: &PoeModel, file: &str) -> Result<(), TestCaseError> {
    prop_assert!((1..=MAX_JOINTS).contains(&m.joints.len()));
    prop_assert!(m.is_finite());
    prop_assert_eq!(m.validate(), Ok(()));
    for j in &m.joints {
        prop_assert!(j.screw.iter().all(|x| x.is_finite()));
        prop_assert!(j.offset.is_finite());
        prop_assert!(j.limits.iter().all(|x| x.is_finite()) && j.limits[0] < j.limits[1]);
        prop_assert_eq!(j.check(), Ok(()));
    }
    prop_assert!(m
        .home
        .rot
        .iter()
        .chain(m.home.trans.iter())
        .all(|x| x.is_finite()));
    prop_assert!(Se3::orthonormality_error(&m.home.rot) < 1e-12 && m.home.rot.determinant() > 0.0);
    let text = formats::model_to_json(m);
    let back = formats::parse_model(&text, file).map_err(|e| {
        TestCaseError::fail(format!("an accepted model does not reload: {e}\n{text}"))
    })?;
    prop_assert_eq!(
        (&back.name, &back.length_unit, back.home),
        (&m.name, &m.length_unit, m.home)
    );
    prop_assert_eq!(back.joints.len(), m.joints.len());
    for (a, b) in back.joints.iter().zip(&m.joints) {
        prop_assert_eq!((a.kind, a.offset, a.limits), (b.kind, b.offset, b.limits));
        // Reloading re-projects revolute screws, which may move the last digits.
        let scale = b.screw.amax().max(1.0);
        prop_assert!(
            (a.screw - b.screw).amax() <= 1e-12 * scale,
            "{} vs {}",
            a.screw,
            b.screw
        );
    }
    Ok(())
}

/// Checks everything an Ok measurement set must satisfy, including its round trip.
fn check_measurements(
    set: &MeasurementSet,
    file: &str,
    expected: Option<usize>,
) -> Result<(), TestCaseError> {
    if let Some(s) = &set.sigma {
        prop_assert!(s.check().is_ok() && s.position > 0.0 && s.rotation > 0.0);
    }
    if !set.samples.is_empty() {
        prop_assert!((1..=MAX_JOINTS).contains(&set.n_joints));
    }
    if let Some(e) = expected {
        prop_assert_eq!(set.n_joints, e);
    }
    for s in &set.samples {
        prop_assert!(s.q.iter().all(|x| x.is_finite()));
        prop_assert!(s.q[set.n_joints.min(MAX_JOINTS)..]
            .iter()
            .all(|&x| x == 0.0));
        if let Some(sg) = &s.sigma {
            prop_assert!(sg.check().is_ok() && sg.position > 0.0 && sg.rotation > 0.0);
        }
        match &s.target {
            Target::Pose(p) => {
                prop_assert!(p.rot.iter().chain(p.trans.iter()).all(|x| x.is_finite()));
                prop_assert!(
                    Se3::orthonormality_error(&p.rot) < 1e-12 && p.rot.determinant() > 0.0
                );
            }
            Target::Position { position, point } => {
                prop_assert!(position.iter().chain(point.iter()).all(|x| x.is_finite()));
            }
            Target::Named { position, target } => {
                prop_assert!(position.iter().all(|x| x.is_finite()));
                prop_assert!(*target < set.targets.len());
                // Named targets do not go on the wire.
                continue;
            }
        }
        // What the daemon does next: the sample goes on the wire as a record.
        let r = SampleRecord::from_sample(s);
        prop_assert_eq!(r.to_sample(0, set.n_joints), Ok(*s));
    }
    let text = formats::measurements_to_json(set);
    let back = formats::parse_measurements(&text, file, expected).map_err(|e| {
        TestCaseError::fail(format!("an accepted set does not reload: {e}\n{text}"))
    })?;
    prop_assert_eq!(&back, set);
    Ok(())
}

/// A load's result: an error names the file first, an Ok value passes `ok`.
fn check_load<T>(
    r: Result<T, LoadError>,
    file: &str,
    ok: impl FnOnce(&T) -> Result<(), TestCaseError>,
) -> Result<bool, TestCaseError> {
    match r {
        Ok(v) => {
            ok(&v)?;
            Ok(true)
        }
        Err(e) => {
            let text = e.to_string();
            prop_assert!(
                text.starts_with(&format!("{file}: ")),
                "{text:?} does not start with {file:?}"
            );
            match &e {
                LoadError::Invalid { field, message, .. }
                | LoadError::Syntax { field, message, .. } => {
                    prop_assert!(!field.is_empty() && !message.is_empty(), "{text}");
                }
                LoadError::Format { .. } => {}
                LoadError::Io { .. } => prop_assert!(false, "an I/O error from text: {text}"),
            }
            Ok(false)
        }
    }
}

fn check_model_text(text: &str, file: &str) -> Result<bool, TestCaseError> {
    check_load(formats::parse_model(text, file), file, |m| {
        check_model(m, file)
    })
}

fn check_measurements_text(
    text: &str,
    file: &str,
    expected: Option<usize>,
) -> Result<bool, TestCaseError> {
    check_load(
        formats::parse_measurements(text, file, expected),
        file,
        |s| check_measurements(s, file, expected),
    )
}

/// A valid measurement set of a built-in robot, from its forward kinematics.
fn measurement_set() -> impl Strategy<Value = MeasurementSet> {
    (0usize..builtin::BUILTINS.len()).prop_flat_map(|b| {
        let model = builtin::builtin(builtin::BUILTINS[b].0).unwrap();
        let n = model.dof();
        let sample = (
            prop::collection::vec(-3.0..3.0f64, n),
            any::<bool>(),
            prop_oneof![Just([0.0; 3]), prop::array::uniform3(-100.0..100.0f64)],
            prop::option::of((1e-3..10.0f64, 1e-5..1.0f64)),
        );
        (
            "\\PC{0,12}",
            prop::option::of((1e-3..10.0f64, 1e-5..1.0f64)),
            prop::collection::vec(sample, 0..10),
        )
            .prop_map(move |(robot, sigma, samples)| MeasurementSet {
                robot,
                n_joints: n,
                sigma: sigma.map(|(position, rotation)| Sigma { position, rotation }),
                samples: samples
                    .into_iter()
                    .map(|(q, pose, point, sigma)| {
                        let tf = model.forward(&q);
                        let target = if pose {
                            Target::Pose(tf)
                        } else {
                            Target::Position {
                                position: tf.transform_point(&Vector3::from(point)),
                                point: Vector3::from(point),
                            }
                        };
                        let sigma = sigma.map(|(position, rotation)| Sigma { position, rotation });
                        Sample::new(&q, target, sigma)
                    })
                    .collect(),
                ..Default::default()
            })
    })
}

/// An edit of a JSON document at one node (by index in a pre-order walk).
#[derive(Clone, Debug)]
enum JsonEdit {
    /// Replaces the node by a raw token.
    Replace(String),
    /// Drops the node (a member or an element).
    Remove,
    /// Writes the node twice (a duplicate key, or an extra element).
    Duplicate,
    /// Adds a raw `"key": value` member (to an object node).
    AddMember(String),
}

fn raw_token() -> impl Strategy<Value = String> {
    prop_oneof![
        3 => prop::sample::select(vec![
            "NaN", "-NaN", "nan", "Infinity", "-Infinity", "inf", "1e400", "-1e400", "1e309",
            "2e308", "1.7976931348623157e308", "-1.7976931348623157e308", "4.9e-324", "1e-400",
            "2.2250738585072014e-308", "0", "-0", "-0.0", "1e30", "-1e30", "1e300", "-1e300",
            "99999999999999999999999999999", "18446744073709551616", "-9223372036854775809", "1",
            "2", "3.141592653589793", "-3.141592653589793", "0.5", "null", "true", "false", "\"\"",
            "\"1\"", "\"revolute\"", "\"prismatic\"", "\"helical\"", "\"rotary\"",
            "\"poe-model/1\"", "\"poe-measurements/1\"", "\"poe-model/2\"", "[]", "[0]",
            "[1,2,3]", "[0,0,1]", "[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]",
            "[[1,0,0,0],[0,1,0,0],[0,0,-1,0],[0,0,0,1]]", "{}",
            "{\"position\":1,\"rotation\":1}", "{\"position\":0,\"rotation\":1}",
            "{\"position\":1e-320,\"rotation\":1e-320}", "-", "1e", "0x10", "01", ".5", "1.",
            "+1", "\"\\ud800\"",
        ]).prop_map(String::from),
        // Deeper than serde_json's recursion limit of 128.
        1 => Just("[".repeat(130) + &"]".repeat(130)),
        1 => nasty_f64()
            .prop_map(|x| if x.is_finite() { format!("{x:e}") } else { format!("{x}") }),
        1 => prop::collection::vec(-1e3..1e3f64, 0..20)
            .prop_map(|xs| serde_json::to_string(&xs).unwrap()),
    ]
}

fn json_edit() -> impl Strategy<Value = (Index, JsonEdit)> {
    let edit = prop_oneof![
        4 => raw_token().prop_map(JsonEdit::Replace),
        2 => Just(JsonEdit::Remove),
        2 => Just(JsonEdit::Duplicate),
        1 => (
            prop::sample::select(vec![
                "format", "name", "length_unit", "joints", "home", "kind", "w", "v", "offset",
                "limits", "robot", "sigma", "samples", "q", "pose", "position", "point",
                "rotation", "extra",
            ]),
            raw_token(),
        )
            .prop_map(|(k, v)| JsonEdit::AddMember(format!("\"{k}\":{v}"))),
    ];
    (any::<Index>(), edit)
}

fn count_nodes(v: &Value) -> usize {
    1 + match v {
        Value::Object(m) => m.values().map(count_nodes).sum(),
        Value::Array(a) => a.iter().map(count_nodes).sum(),
        _ => 0,
    }
}

/// Writes `v` as JSON, applying `edit` at pre-order node `target`.
fn write_edited(v: &Value, target: usize, edit: &JsonEdit, next: &mut usize, out: &mut String) {
    let me = *next;
    *next += 1;
    if me == target {
        if let JsonEdit::Replace(tok) = edit {
            out.push_str(tok);
            *next += count_nodes(v) - 1;
            return;
        }
    }
    // How often to write the child whose pre-order index is `c`.
    let times = |c: usize| match edit {
        JsonEdit::Remove if c == target => 0,
        JsonEdit::Duplicate if c == target => 2,
        _ => 1,
    };
    match v {
        Value::Object(m) => {
            out.push('{');
            let mut first = true;
            for (k, c) in m {
                let start = *next;
                if times(start) == 0 {
                    *next += count_nodes(c);
                    continue;
                }
                for _ in 0..times(start) {
                    *next = start;
                    if !first {
                        out.push(',');
                    }
                    first = false;
                    out.push_str(&Value::String(k.clone()).to_string());
                    out.push(':');
                    write_edited(c, target, edit, next, out);
                }
            }
            if let (true, JsonEdit::AddMember(kv)) = (me == target, edit) {
                if !first {
                    out.push(',');
                }
                out.push_str(kv);
            }
            out.push('}');
        }
        Value::Array(a) => {
            out.push('[');
            let mut first = true;
            for c in a {
                let start = *next;
                if times(start) == 0 {
                    *next += count_nodes(c);
                    continue;
                }
                for _ in 0..times(start) {
                    *next = start;
                    if !first {
                        out.push(',');
                    }
                    first = false;
                    write_edited(c, target, edit, next, out);
                }
            }
            out.push(']');
        }
        leaf => out.push_str(&leaf.to_string()),
    }
}

/// Applies edits to a valid document, then perhaps truncates it.
fn edit_document(text: &str, edits: &[(Index, JsonEdit)], cut: Option<usize>) -> String {
    let mut doc = text.to_string();
    for (i, e) in edits {
        let Ok(v) = serde_json::from_str::<Value>(&doc) else {
            break;
        };
        let mut out = String::new();
        write_edited(&v, i.index(count_nodes(&v)), e, &mut 0, &mut out);
        doc = out;
    }
    if let Some(c) = cut {
        let mut k = c % (doc.len() + 1);
        while !doc.is_char_boundary(k) {
            k -= 1;
        }
        doc.truncate(k);
    }
    doc
}

fn expected_joints(n: usize) -> impl Strategy<Value = Option<usize>> {
    prop_oneof![
        3 => Just(Some(n)),
        2 => Just(None),
        1 => (0usize..=20).prop_map(Some),
        1 => any::<usize>().prop_map(Some),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: cases(1000), ..ProptestConfig::default() })]

    #[test]
    fn valid_models_load_and_round_trip(m in model(), file in file_name()) {
        let text = formats::model_to_json(&m);
        let back = formats::parse_model(&text, &file)
            .map_err(|e| TestCaseError::fail(format!("{e}\n{text}")))?;
        check_model(&back, &file)?;
        for (a, b) in back.joints.iter().zip(&m.joints) {
            prop_assert_eq!((a.kind, a.offset, a.limits), (b.kind, b.offset, b.limits));
        }
        prop_assert_eq!(back.home, m.home);
    }

    #[test]
    fn valid_measurement_sets_load_and_round_trip(set in measurement_set(), file in file_name()) {
        let text = formats::measurements_to_json(&set);
        let back = formats::parse_measurements(&text, &file, Some(set.n_joints))
            .map_err(|e| TestCaseError::fail(format!("{e}\n{text}")))?;
        check_measurements(&back, &file, Some(set.n_joints))?;
        prop_assert_eq!(back.samples.len(), set.samples.len());
        for (a, b) in back.samples.iter().zip(&set.samples) {
            prop_assert_eq!((a.q, a.sigma), (b.q, b.sigma));
            match (a.target, b.target) {
                (Target::Pose(x), Target::Pose(y)) => {
                    prop_assert_eq!(x.trans, y.trans);
                    prop_assert!((x.rot - y.rot).amax() < 1e-12);
                }
                (x, y) => prop_assert_eq!(x, y),
            }
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: cases(4000), ..ProptestConfig::default() })]

    #[test]
    fn mutated_models_load_only_when_sound(
        b in 0usize..builtin::BUILTINS.len(),
        edits in prop::collection::vec(json_edit(), 1..3),
        cut in prop::option::weighted(0.15, any::<usize>()),
        file in file_name(),
    ) {
        let m = builtin::builtin(builtin::BUILTINS[b].0).unwrap();
        let text = edit_document(&formats::model_to_json(&m), &edits, cut);
        check_model_text(&text, &file)?;
    }

    #[test]
    fn mutated_measurements_load_only_when_sound(
        (set, expected) in measurement_set().prop_flat_map(|s| {
            let n = s.n_joints;
            (Just(s), expected_joints(n))
        }),
        edits in prop::collection::vec(json_edit(), 1..3),
        cut in prop::option::weighted(0.15, any::<usize>()),
        file in file_name(),
    ) {
        let text = edit_document(&formats::measurements_to_json(&set), &edits, cut);
        check_measurements_text(&text, &file, expected)?;
    }

    #[test]
    fn arbitrary_text_never_panics(
        text in prop_oneof![
            any::<String>(),
            "[\\[\\]{}:,\" 0-9eE.+-]{0,64}",
            "\\{\"format\": ?\"poe-(model|measurements)/1\"[\\[\\]{}:,\" 0-9a-z.-]{0,64}",
        ],
        file in file_name(),
        expected in expected_joints(6),
    ) {
        check_model_text(&text, &file)?;
        check_measurements_text(&text, &file, expected)?;
    }
}

#[test]
fn json_edits_do_what_they_say() {
    // The mutation machinery itself: each edit changes the document as described.
    let doc = r#"{"a":[1,2],"b":{"c":3}}"#;
    let v: Value = serde_json::from_str(doc).unwrap();
    let edit = |i: usize, e: JsonEdit| {
        let mut out = String::new();
        write_edited(&v, i, &e, &mut 0, &mut out);
        out
    };
    // Pre-order: 0 root, 1 a, 2 a[0], 3 a[1], 4 b, 5 c.
    assert_eq!(edit(0, JsonEdit::Duplicate), doc);
    assert_eq!(
        edit(2, JsonEdit::Replace("NaN".into())),
        r#"{"a":[NaN,2],"b":{"c":3}}"#
    );
    assert_eq!(
        edit(1, JsonEdit::Replace("1e400".into())),
        r#"{"a":1e400,"b":{"c":3}}"#
    );
    assert_eq!(
        edit(5, JsonEdit::Replace("x".into())),
        r#"{"a":[1,2],"b":{"c":x}}"#
    );
    assert_eq!(edit(3, JsonEdit::Remove), r#"{"a":[1],"b":{"c":3}}"#);
    assert_eq!(edit(1, JsonEdit::Remove), r#"{"b":{"c":3}}"#);
    assert_eq!(
        edit(5, JsonEdit::Duplicate),
        r#"{"a":[1,2],"b":{"c":3,"c":3}}"#
    );
    assert_eq!(edit(2, JsonEdit::Duplicate), r#"{"a":[1,1,2],"b":{"c":3}}"#);
    assert_eq!(
        edit(4, JsonEdit::AddMember("\"d\":0".into())),
        r#"{"a":[1,2],"b":{"c":3,"d":0}}"#
    );
    assert_eq!(
        edit_document(doc, &[], Some(doc.len() + 1)),
        "",
        "a cut at 0 empties the document"
    );
}

#[test]
fn regression_loader_errors_name_the_file() {
    let puma = formats::model_to_json(&builtin::puma560_nominal());
    let cases: Vec<(String, &str)> = vec![
        (
            puma.replacen("-100.0", "NaN", 1),
            "joints[2]: expected value",
        ),
        (puma.replacen("-100.0", "1e400", 1), "out of range"),
        (
            {
                let mut v: Value = serde_json::from_str(&puma).unwrap();
                v["home"][0][1] = serde_json::json!(1e308);
                v.to_string()
            },
            "home[0][1]: 1e308 is out of range",
        ),
        (
            puma.replacen("-100.0", "-1e400", 1),
            "joints[2]: number out of range",
        ),
        (puma[..puma.len() / 2].to_string(), "EOF"),
        (
            puma.replacen("\"kind\": \"revolute\"", "\"kind\": \"prismatic\"", 1),
            "joints[0]",
        ),
        (
            puma.replacen("\"name\"", "\"name\": \"x\", \"name\"", 1),
            "duplicate field",
        ),
        (String::new(), "document"),
    ];
    for (text, needle) in cases {
        let e = formats::parse_model(&text, "weird name ü.json")
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("weird name ü.json: "), "{e}");
        assert!(e.contains(needle), "{needle}: {e}");
    }
}

#[test]
fn regression_prismatic_joint_with_limits_of_plus_minus_pi_reloads() {
    // FAILS until fixed (and so does `valid_models_load_and_round_trip`). A prismatic joint
    // whose travel is exactly [-pi, pi] loads; `model_to_json` then leaves the limits out (they
    // equal the revolute default), and a prismatic joint without limits does not load: an
    // accepted model that cannot be written and read back (the daemon stores models as
    // `poe-model/1`).
    let text = r#"{"format": "poe-model/1", "name": "p", "joints": [
        {"kind": "prismatic", "w": [0, 0, 0], "v": [0, 0, 1], "limits": [-3.141592653589793, 3.141592653589793]}],
        "home": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}"#;
    let m = formats::parse_model(text, "p.json").unwrap();
    let again = formats::model_to_json(&m);
    let back = formats::parse_model(&again, "p2.json");
    assert!(back.is_ok(), "{}\n{again}", back.unwrap_err());
    assert_eq!(back.unwrap(), m);
}

// ---------------------------------------------------------------------------------------------
// Known gaps: values every decoder accepts (finite, positive) that break what comes next.
// Ignored so that CI stays green; `cargo test -p poe-calib-proto --test decoders -- --ignored`
// runs them, and each fails until its gap is closed.

#[test]
fn regression_huge_screws_are_refused_not_overflowed() {
    // Joint 2's v = (0, 0, -100) as (0, 0, 1e308) keeps w . v = 0, but its forward kinematics
    // would overflow at q2 = 3 (inside its limits): the loader refuses it, naming the joint.
    let text = formats::model_to_json(&builtin::puma560_nominal()).replacen("-100.0", "1e308", 1);
    let e = formats::parse_model(&text, "m.json")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("m.json") && e.contains("joints[") && e.contains("out of range"),
        "{e}"
    );
    // Within the bounds, forward kinematics is finite over the whole range of the limits.
    let text = formats::model_to_json(&builtin::puma560_nominal()).replacen("-100.0", "1e9", 1);
    let m = formats::parse_model(&text, "m.json").unwrap();
    let tf = m.forward(&[0.0, 0.0, std::f64::consts::PI, 0.0, 0.0, 0.0]);
    assert!(
        tf.rot.iter().chain(tf.trans.iter()).all(|x| x.is_finite()),
        "{tf:?}"
    );
}

#[test]
fn regression_denormal_sigmas_are_refused() {
    // The solver weighs rows by 1 / sigma; 1 / 5e-324 would be infinite.
    let mut r =
        SampleRecord::from_sample(&Sample::new(&[0.0; 6], Target::Pose(Se3::IDENTITY), None));
    r.flags = FLAG_SIGMA;
    for (bad, field) in [(5e-324, "sigma"), (1e-300, "sigma"), (1e300, "sigma[0]")] {
        r.sigma = [bad, 1.0];
        let e = r.to_sample(0, 6).unwrap_err();
        assert_eq!(e.field, field, "{bad}: {e}");
    }
    r.sigma = [1e-9, 1e9];
    let sg = r.to_sample(0, 6).unwrap().sigma.unwrap();
    assert!((1.0 / sg.position).is_finite() && (1.0 / sg.rotation).is_finite());
}
