//! Fuzzes `formats::parse_model` (`poe-model/1`); the invariants are in `src/lib.rs`.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| poe_calib_fuzz::check_model_json(data));
