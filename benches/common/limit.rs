//! The hardware limit each bench case is compared with (issue 13): the
//! exponentials the case must evaluate times the measured cost of one
//! vectorised exponential, plus its GEMM-like flops at the measured GEMM
//! peak, both on one core, in CPU time. Measured once per bench run and
//! printed, so every figure comes with its distance from the hardware.

#![allow(dead_code)]

use std::time::{Duration, Instant};

use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, Par};
use pilcod::core::moments::gp::exp_in_place;

/// CPU time consumed by this thread so far (`CLOCK_THREAD_CPUTIME_ID`,
/// nanosecond resolution), if the system has that clock.
pub fn thread_cpu_time() -> Option<Duration> {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    (rc == 0).then(|| Duration::new(ts.tv_sec as u64, ts.tv_nsec as u32))
}

/// CPU (or else wall-clock) seconds of `f()`.
pub fn cpu_seconds<T>(f: impl FnOnce() -> T) -> (T, f64) {
    let (c0, w0) = (thread_cpu_time(), Instant::now());
    let out = std::hint::black_box(f());
    let s = match (c0, thread_cpu_time()) {
        (Some(a), Some(b)) => b.saturating_sub(a),
        _ => w0.elapsed(),
    };
    (out, s.as_secs_f64())
}

/// Runs `f` `iters` times and returns the CPU (or else wall-clock) time.
pub fn timed<T>(iters: u64, mut f: impl FnMut() -> T) -> Duration {
    let (cpu0, wall0) = (thread_cpu_time(), Instant::now());
    for _ in 0..iters {
        std::hint::black_box(f());
    }
    match (cpu0, thread_cpu_time()) {
        (Some(a), Some(b)) => b.saturating_sub(a),
        _ => wall0.elapsed(),
    }
}

/// Min and median CPU seconds of `runs` calls of `f`.
pub fn min_median(runs: usize, mut f: impl FnMut()) -> (f64, f64) {
    let mut t: Vec<f64> = (0..runs).map(|_| cpu_seconds(&mut f).1).collect();
    t.sort_by(f64::total_cmp);
    (t[0], t[t.len() / 2])
}

/// The measured costs of the two primitives.
#[derive(Debug, Clone, Copy)]
pub struct Limits {
    /// Seconds per exponential (the kernels' vectorised exp over an
    /// L1-resident buffer, best of several trials).
    pub exp_s: f64,
    /// Flops per second of a square in-cache GEMM (faer, one thread, best of
    /// several trials).
    pub gemm_flops: f64,
}

impl Limits {
    /// Measures both (about half a second) and prints them with the load.
    pub fn measure() -> Limits {
        // The kernels' exponential is branch-free, so its cost does not
        // depend on the values (the buffer runs off to +∞ after a few
        // passes; no subnormals arise).
        let mut buf = vec![0.0; 2048];
        let reps = 2000;
        let exp_s = (0..7)
            .map(|_| {
                buf.fill(-1.0);
                cpu_seconds(|| {
                    for _ in 0..reps {
                        exp_in_place(std::hint::black_box(&mut buf));
                    }
                })
                .1
            })
            .fold(f64::INFINITY, f64::min)
            / (reps as f64 * buf.len() as f64);
        let k = 192;
        let a = Mat::<f64>::from_fn(k, k, |i, j| ((i * 7 + j) % 11) as f64 * 0.1);
        let b = Mat::<f64>::from_fn(k, k, |i, j| ((i + 3 * j) % 13) as f64 * 0.1);
        let mut c = Mat::<f64>::zeros(k, k);
        let gemms = 20;
        let gemm_s = (0..7)
            .map(|_| {
                cpu_seconds(|| {
                    for _ in 0..gemms {
                        matmul(
                            c.as_mut(),
                            Accum::Replace,
                            a.as_ref(),
                            b.as_ref(),
                            1.0,
                            Par::Seq,
                        );
                    }
                })
                .1
            })
            .fold(f64::INFINITY, f64::min);
        let gemm_flops = 2.0 * (k * k * k * gemms) as f64 / gemm_s;
        let l = Limits { exp_s, gemm_flops };
        println!(
            "limit: one exp {:.3} ns, GEMM peak {:.1} GFlop/s (one core, CPU time; load {})",
            exp_s * 1e9,
            gemm_flops * 1e-9,
            load()
        );
        l
    }

    /// The limit of a case with `exps` exponentials and `flops` GEMM flops.
    pub fn seconds(&self, exps: f64, flops: f64) -> f64 {
        exps * self.exp_s + flops / self.gemm_flops
    }
}

/// Whether this is a real bench run (`cargo bench` passes `--bench`);
/// under `cargo test` criterion runs each case once as a smoke test and the
/// limit figures are skipped.
pub fn benchmarking() -> bool {
    std::env::args().any(|a| a == "--bench")
}

/// The 1-minute load average.
pub fn load() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .ok()
        .and_then(|s| s.split_whitespace().next().map(str::to_owned))
        .unwrap_or_else(|| "?".into())
}

/// Exponentials and GEMM flops of one exact moment-matching call at n
/// support points, A inputs, E outputs (MATH.md §2 as `moments::gp`
/// computes it: n per output for q, n² per pair a ≠ b, n(n+1)/2 per a = b;
/// 2A flops per visited entry for the exponent, another 2A with the
/// Jacobians for Y = Pᵀ A_a).
pub fn moment_matching(n: usize, a: usize, e: usize, jacobians: bool) -> (f64, f64) {
    let (n, a, e) = (n as f64, a as f64, e as f64);
    let visited = e * (e - 1.0) / 2.0 * n * n + e * n * (n + 1.0) / 2.0;
    let flops = visited * 2.0 * a * if jacobians { 2.0 } else { 1.0 };
    (visited + e * n, flops)
}

/// Prints a case's figure against its limit.
pub fn report(case: &str, (min, median): (f64, f64), limit_s: f64) {
    println!(
        "limit: {case}: min {} median {} | limit {} | ratio {:.2} (median/limit) | load {}",
        fmt(min),
        fmt(median),
        fmt(limit_s),
        median / limit_s,
        load()
    );
}

fn fmt(s: f64) -> String {
    if s >= 1.0 {
        format!("{s:.3} s")
    } else if s >= 1e-3 {
        format!("{:.3} ms", s * 1e3)
    } else {
        format!("{:.1} µs", s * 1e6)
    }
}
