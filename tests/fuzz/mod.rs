//! The fuzz runner: structured generators, byte mutations on top, and per-case checks of the properties every
//! decoder must hold. See tests/fuzz_decoders.rs for the targets and the environment variables.

pub mod counting_alloc;
pub mod json_gen;
pub mod kserve_gen;
pub mod mutate;
pub mod npy_gen;
pub mod ply_gen;
pub mod rng;
pub mod scanner_gen;
pub mod text_gen;

use std::panic::AssertUnwindSafe;
use std::sync::mpsc::{RecvTimeoutError, channel};
use std::time::{Duration, Instant};

use geoattn::Error;
use rng::Rng;

/// One input: the bytes, and for KServe v2 HTTP the `Inference-Header-Content-Length` value sent with them.
pub struct Case {
    pub bytes: Vec<u8>,
    pub header: Option<Vec<u8>>,
}

impl From<Vec<u8>> for Case {
    fn from(bytes: Vec<u8>) -> Self {
        Case { bytes, header: None }
    }
}

pub struct Target {
    pub name: &'static str,
    pub generate: fn(&mut Rng) -> Case,
    /// The decoder under test: the number of points, or the error a client would get.
    pub decode: fn(&Case) -> Result<usize, Error>,
    /// Peak heap bytes a decode may use per input byte, on top of [`FIXED_BYTES`]. Each target's value says why.
    pub bytes_per_input_byte: usize,
    /// Peak heap bytes a decode may use whatever its input: [`FIXED_BYTES`], or more where a target says why.
    pub fixed_bytes: usize,
}

/// Heap any decode may use whatever its input: serde_json's scratch, error messages, parser state.
pub const FIXED_BYTES: usize = 32 * 1024;

/// Cases per target when the environment sets no budget: what CI runs, about half a minute for all targets
/// on two cores.
pub const DEFAULT_CASES: u64 = 10_000;

/// A case that takes this long has hung: inputs are kilobytes, decodes take microseconds.
const HANG: Duration = Duration::from_secs(30);

struct Budget {
    cases: Option<u64>,
    time: Option<Duration>,
    seed: u64,
    first: u64,
}

fn env<T: std::str::FromStr>(name: &str) -> Option<T> {
    let v = std::env::var(name).ok()?;
    Some(v.trim().parse().unwrap_or_else(|_| panic!("{name}={v:?} is not a number")))
}

impl Budget {
    fn from_env() -> Self {
        let time = env::<f64>("GEOATTN_FUZZ_SECS").map(Duration::from_secs_f64);
        Budget {
            cases: env("GEOATTN_FUZZ_ITERS").or(if time.is_some() { None } else { Some(DEFAULT_CASES) }),
            time,
            seed: env("GEOATTN_FUZZ_SEED").unwrap_or(0),
            first: env("GEOATTN_FUZZ_FIRST").unwrap_or(0),
        }
    }

    fn done(&self, cases: u64, started: Instant) -> bool {
        self.cases.is_some_and(|n| cases >= n) || self.time.is_some_and(|t| started.elapsed() >= t)
    }
}

/// What the run saw, for the summary line.
#[derive(Default)]
struct Tally {
    cases: u64,
    accepted: u64,
    rejected: u64,
    largest_input: usize,
    worst_ratio: f64,
    highest_peak: usize,
    /// Cases that were not mutated, and of those the ones decoded: how much of the grammar gets past the checks.
    clean: u64,
    clean_accepted: u64,
    slowest: Duration,
}

/// Why a case failed: everything needed to replay it.
fn failure(target: &Target, budget: &Budget, index: u64, case: &Case, what: String) -> String {
    let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("fuzz-failures");
    let path = dir.join(format!("{}-{}-{index}.bin", target.name, budget.seed));
    let _ = std::fs::create_dir_all(&dir).and_then(|_| std::fs::write(&path, &case.bytes));
    let shown: String = String::from_utf8_lossy(&case.bytes[..case.bytes.len().min(600)]).escape_debug().collect();
    format!(
        "fuzz {}: case {index}: {what}\n  replay: GEOATTN_FUZZ_SEED={} GEOATTN_FUZZ_FIRST={index} GEOATTN_FUZZ_ITERS=1 \
         cargo test --release --test fuzz_decoders {}\n  input ({} bytes, saved to {}), header {:?}: {shown}",
        target.name,
        budget.seed,
        target.name,
        case.bytes.len(),
        path.display(),
        case.header.as_ref().map(|h| String::from_utf8_lossy(h).into_owned()),
    )
}

fn case_seed(target: &Target, base: u64, index: u64) -> u64 {
    let name = target.name.bytes().fold(0u64, |h, b| rng::mix(h ^ b as u64));
    rng::mix(base ^ name).wrapping_add(index)
}

/// Run one case through every check; `Err` says which property broke.
fn check(target: &Target, case: &Case, mutated: bool, tally: &mut Tally) -> Result<(), String> {
    let started = Instant::now();
    let (answer, peak) =
        counting_alloc::peak_bytes_of(|| std::panic::catch_unwind(AssertUnwindSafe(|| (target.decode)(case))));
    let took = started.elapsed();
    let len = case.bytes.len() + case.header.as_ref().map_or(0, Vec::len);
    tally.cases += 1;
    tally.clean += u64::from(!mutated);
    tally.largest_input = tally.largest_input.max(len);
    tally.slowest = tally.slowest.max(took);
    tally.highest_peak = tally.highest_peak.max(peak);
    tally.worst_ratio = tally.worst_ratio.max(peak.saturating_sub(target.fixed_bytes) as f64 / len.max(1) as f64);
    match answer {
        Err(_) => return Err("the decoder panicked (message above)".into()),
        Ok(Ok(_)) => {
            tally.accepted += 1;
            tally.clean_accepted += u64::from(!mutated);
        }
        Ok(Err(e)) => {
            let status = geoattn::api::status::http_status(&e);
            if !status.is_client_error() {
                return Err(format!("answered {status} ({e}); bad input is the client's fault, a 4xx"));
            }
            tally.rejected += 1;
        }
    }
    let bound = target.bytes_per_input_byte * len + target.fixed_bytes;
    if peak > bound {
        return Err(format!("used {peak} heap bytes at peak for {len} input bytes, over the bound of {bound}"));
    }
    Ok(())
}

/// Fuzz `target` for the budget the environment gives ([`DEFAULT_CASES`] by default) and print what it saw.
pub fn run(target: Target) {
    let (progress_tx, progress) = channel::<u64>();
    let worker = std::thread::spawn(move || -> Result<Tally, String> {
        let budget = Budget::from_env();
        let mut tally = Tally::default();
        let started = Instant::now();
        let mut index = budget.first;
        while !budget.done(index - budget.first, started) {
            let mut rng = Rng::new(case_seed(&target, budget.seed, index));
            rng.calm = rng.chance(50);
            let mut case = (target.generate)(&mut rng);
            let mutated = rng.chance(50);
            if mutated {
                case.bytes = mutate::mutate(&mut rng, case.bytes);
            }
            check(&target, &case, mutated, &mut tally).map_err(|what| failure(&target, &budget, index, &case, what))?;
            let _ = progress_tx.send(index);
            index += 1;
        }
        let budget_text = match budget.time {
            Some(t) => format!("{:.0} s", t.as_secs_f64()),
            None => format!("{} cases", budget.cases.unwrap_or(0)),
        };
        eprintln!(
            "fuzz {}: {} cases ({} accepted, {} rejected; {} of {} unmutated accepted) in {:.1} s [budget \
             {budget_text}, seed {}]; largest input {} B, highest peak heap {} B, <= {:.2} B per input byte + {} KiB, \
             slowest case {:.2} ms",
            target.name,
            tally.cases,
            tally.accepted,
            tally.rejected,
            tally.clean_accepted,
            tally.clean,
            started.elapsed().as_secs_f64(),
            budget.seed,
            tally.largest_input,
            tally.highest_peak,
            tally.worst_ratio,
            target.fixed_bytes / 1024,
            tally.slowest.as_secs_f64() * 1e3,
        );
        Ok(tally)
    });
    let mut last = None;
    loop {
        match progress.recv_timeout(HANG) {
            Ok(index) => last = Some(index),
            Err(RecvTimeoutError::Disconnected) => break,
            Err(RecvTimeoutError::Timeout) => panic!(
                "a case ran over {HANG:?}: the decoder loops (replay the case after {last:?} with GEOATTN_FUZZ_FIRST)"
            ),
        }
    }
    match worker.join() {
        Ok(Ok(_)) => {}
        Ok(Err(failure)) => panic!("{failure}"),
        Err(_) => panic!("the fuzz runner itself panicked"),
    }
}
