//! Fuzzes a batch's shared memory: `BatchHeader` (its layout and `robot()`), then
//! `SampleRecord::to_sample` for every record; the invariants are in `src/lib.rs`.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| poe_calib_fuzz::check_batch(data));
