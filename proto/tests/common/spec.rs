//! What the decoders must do, written out independently of their code, and the heap meter
//! that bounds what a decode may hold. Shared by `decoders.rs` and the fuzz targets
//! (`fuzz/src/lib.rs` includes this file), so the two check one specification.

#![allow(dead_code)]

use nalgebra::Matrix3;
use poe_calib_proto::formats::ORTHONORMAL_TOLERANCE;
use poe_calib_proto::wire::{
    SampleRecord, FLAG_SIGMA, KIND_POSE, KIND_POSITION, MAX_CONTROL_BYTES,
};
use poe_calib_proto::MAX_JOINTS;

pub mod meter {
    use std::alloc::{GlobalAlloc, Layout, System};
    use std::cell::Cell;

    pub struct Meter;

    thread_local! {
        static ON: Cell<bool> = const { Cell::new(false) };
        static LIVE: Cell<isize> = const { Cell::new(0) };
        static PEAK: Cell<isize> = const { Cell::new(0) };
    }

    fn note(delta: isize) {
        // `try_with`: the thread-locals are const-initialised and have no destructor, so this
        // never allocates; during thread teardown it just does nothing.
        let _ = ON.try_with(|on| {
            if on.get() {
                let live = LIVE.get() + delta;
                LIVE.set(live);
                if live > PEAK.get() {
                    PEAK.set(live);
                }
            }
        });
    }

    unsafe impl GlobalAlloc for Meter {
        unsafe fn alloc(&self, l: Layout) -> *mut u8 {
            let p = unsafe { System.alloc(l) };
            if !p.is_null() {
                note(l.size() as isize);
            }
            p
        }
        unsafe fn alloc_zeroed(&self, l: Layout) -> *mut u8 {
            let p = unsafe { System.alloc_zeroed(l) };
            if !p.is_null() {
                note(l.size() as isize);
            }
            p
        }
        unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
            unsafe { System.dealloc(p, l) };
            note(-(l.size() as isize));
        }
        unsafe fn realloc(&self, p: *mut u8, l: Layout, new: usize) -> *mut u8 {
            let q = unsafe { System.realloc(p, l, new) };
            if !q.is_null() {
                note(new as isize - l.size() as isize);
            }
            q
        }
    }

    /// Runs `f`; returns its result and the peak heap bytes this thread held during it (the
    /// result included).
    pub fn peak<R>(f: impl FnOnce() -> R) -> (R, usize) {
        LIVE.set(0);
        PEAK.set(0);
        ON.set(true);
        let r = f();
        ON.set(false);
        (r, PEAK.get().max(0) as usize)
    }
}

/// The most heap a decode of `len` input bytes may hold: one string claimed (up to the limit)
/// but absent from the input, serde's 1 MiB cap on pre-allocating a sequence, and a constant
/// factor of the input for what the input really holds (a 5-byte `VersionInfo` is 40 bytes in
/// memory, and a `Vec` grows by doubling).
pub fn decode_heap_bound(len: usize) -> usize {
    MAX_CONTROL_BYTES + (1 << 20) + 32 * len + (64 << 10)
}

/// `|R^T R - I|` (max-abs), as docs/PROTOCOL.md §3 defines it.
pub fn orthonormality(r: &Matrix3<f64>) -> f64 {
    let mut worst: f64 = 0.0;
    for i in 0..3 {
        for j in 0..3 {
            let dot: f64 = (0..3).map(|k| r[(k, i)] * r[(k, j)]).sum();
            let d = (dot - if i == j { 1.0 } else { 0.0 }).abs();
            if d.is_nan() {
                return f64::INFINITY;
            }
            worst = worst.max(d);
        }
    }
    worst
}

/// The fields of `r` that make it invalid with `n` joints (the specification, written out).
pub fn record_faults(r: &SampleRecord, n: usize) -> Vec<String> {
    if n > MAX_JOINTS {
        return vec!["n_joints".into()];
    }
    let mut faults = vec![];
    let mut finite = |name: &str, xs: &[f64]| {
        let mut all = true;
        for (k, x) in xs.iter().enumerate() {
            if !(x.is_finite() && x.abs() <= poe_calib_proto::model::MAX_LENGTH) {
                faults.push(format!("{name}[{k}]"));
                all = false;
            }
        }
        all
    };
    finite("q", &r.q[..n]);
    let mut rest = vec![];
    if r.flags & !FLAG_SIGMA != 0 {
        rest.push("flags".to_string());
    }
    if r.flags & FLAG_SIGMA != 0
        && finite("sigma", &r.sigma)
        && !r.sigma.iter().all(|x| {
            (poe_calib_proto::measurement::SIGMA_MIN..=poe_calib_proto::measurement::SIGMA_MAX)
                .contains(x)
        })
    {
        rest.push("sigma".into());
    }
    match r.kind {
        KIND_POSE => {
            let rot_ok = finite("rotation", &r.rotation);
            finite("translation", &r.translation);
            let m = Matrix3::from_row_slice(&r.rotation);
            if rot_ok && (orthonormality(&m) > ORTHONORMAL_TOLERANCE || m.determinant() < 0.0) {
                rest.push("rotation".into());
            }
        }
        KIND_POSITION => {
            finite("translation", &r.translation);
            finite("point", &r.point);
        }
        _ => rest.push("kind".into()),
    }
    faults.extend(rest);
    faults
}
