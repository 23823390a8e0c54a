use poe_calib_client::{simulate, Noise, SimConfig};
use poe_calib_proto::builtin;
use poe_calib_server::engine::*;
use std::time::Instant;
fn main() {
    let truth = builtin::puma560_actual();
    let nom = builtin::puma560_nominal();
    let ms: Vec<usize> = std::env::args()
        .skip(1)
        .map(|a| a.parse().unwrap())
        .collect();
    for m in ms {
        let data = simulate(
            &truth,
            &SimConfig {
                poses: m,
                noise: Noise::Paper {
                    pos: 1.0,
                    rot: 0.01,
                },
                seed: 1,
                ..Default::default()
            },
        );
        let reps = (200000 / m).max(5);
        let mut ts = vec![];
        let mut it = 0;
        for _ in 0..reps {
            let t = Instant::now();
            let c = calibrate(&nom, &data, &SolveOptions::default()).unwrap();
            ts.push(t.elapsed().as_secs_f64() * 1e6);
            it = c.report.iterations;
        }
        ts.sort_by(f64::total_cmp);
        println!(
            "m={m} iters={it} median {:.1} us  p99 {:.1} us",
            ts[ts.len() / 2],
            ts[ts.len() * 99 / 100]
        );
    }
}
