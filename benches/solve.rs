//! Criterion benchmark of one full calibration solve of the Puma 560 (`cargo bench`).
//! `poe-calib bench` reports the same workload with medians, p99 and allocation counts.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use poe_calib_client::paper_dataset;
use poe_calib_proto::builtin;
use poe_calib_server::engine::{calibrate, SolveOptions};

fn solve(c: &mut Criterion) {
    let nominal = builtin::puma560_nominal();
    let mut group = c.benchmark_group("solve_puma560");
    group.sample_size(20);
    for m in [20usize, 100, 1000] {
        let data = paper_dataset(m, 1);
        group.bench_with_input(BenchmarkId::from_parameter(m), &data, |b, data| {
            b.iter(|| calibrate(&nominal, data, &SolveOptions::default()).unwrap())
        });
    }
    group.finish();
}

criterion_group!(benches, solve);
criterion_main!(benches);
