//! `flywheel bench coverage`: the exact fixed-n coverage of the paired difference
//! intervals (Newcombe's, the default, beside Wald's) over (n, base rate, other rate,
//! correlation), with the chance that no pair is discordant and the mean width: every
//! 2x2 table of n trials weighted by its probability, so the numbers carry no Monte
//! Carlo error. The table in the README's statistics section is its output.
//!
//! With `--anytime`, the confidence sequences instead (`flywheel_core::sequential`):
//! `--sequences` simulated outcome streams per case, each followed to `--max-n`, and
//! the share whose interval missed the truth at some n up to each checkpoint, printed
//! beside alpha (the guarantee: at most alpha, at every n at once).

use anyhow::bail;
use flywheel_core::coverage::{PairedCase, exact};
use flywheel_core::rng::{Rng, derive_seed};
use flywheel_core::sequential::{DifferenceSequence, RateSequence};
use flywheel_core::spec::SequenceKind;
use flywheel_core::stats::{Interval, PairedInterval};

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Trials per case (each is enumerated exactly: about n^3 / 6 tables).
    #[arg(long, value_delimiter = ',', default_values_t = [20u64, 50, 200])]
    n: Vec<u64>,
    /// Cases as BASE:OTHER:CORRELATION (default: rare, tied and typical cases, with few
    /// and with no discordant pairs likely).
    #[arg(long, value_delimiter = ',')]
    cases: Vec<String>,
    #[arg(long, default_value_t = 0.9)]
    confidence: f64,
    /// Simulate the anytime confidence sequences instead.
    #[arg(long)]
    anytime: bool,
    /// With --anytime: streams per case.
    #[arg(long, default_value_t = 1000)]
    sequences: u64,
    /// With --anytime: the longest stream; miscoverage is printed at each power of ten
    /// up to it.
    #[arg(long, default_value_t = 100_000)]
    max_n: u64,
    /// With --anytime: the sequences to simulate.
    #[arg(long, value_delimiter = ',', default_value = "empirical-bernstein,betting",
          value_parser = crate::bench_stopping::sequence_kind)]
    sequence: Vec<SequenceKind>,
    /// With --anytime: the first stream's seed (stream k uses derive_seed(seed, k)).
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

/// The cases the README's table shows: both arms rare or near-certain (discordant
/// pairs rare), strongly correlated arms (few discordant pairs), typical gains.
const CASES: [(f64, f64, f64); 8] = [
    (0.01, 0.01, 0.0),
    (0.02, 0.05, 0.0),
    (0.05, 0.10, 0.3),
    (0.20, 0.20, 0.95),
    (0.50, 0.50, 0.9),
    (0.72, 0.84, 0.6),
    (0.90, 0.95, 0.5),
    (0.97, 0.97, 0.0),
];

fn parse_case(text: &str) -> anyhow::Result<PairedCase> {
    let parts: Vec<f64> = text.split(':').map(str::parse).collect::<Result<_, _>>().map_err(|e| {
        anyhow::anyhow!("--cases {text:?}: {e} (expected BASE:OTHER:CORRELATION, e.g. 0.7:0.8:0.5)")
    })?;
    let [p_base, p_other, correlation] = parts[..] else {
        bail!("--cases {text:?}: expected BASE:OTHER:CORRELATION, e.g. 0.7:0.8:0.5");
    };
    let case = PairedCase { p_base, p_other, correlation };
    case.cells().map_err(|e| anyhow::anyhow!("--cases {text:?}: {e}"))?;
    Ok(case)
}

pub fn run(args: &Args) -> anyhow::Result<()> {
    if !(args.confidence > 0.0 && args.confidence < 1.0) {
        bail!("--confidence {} is outside (0, 1)", args.confidence);
    }
    if args.anytime {
        return anytime(args);
    }
    if let Some(n) = args.n.iter().find(|&&n| n == 0 || n > 1000) {
        bail!("--n {n}: each n must be in 1..=1000 (the enumeration is about n^3 / 6 tables)");
    }
    let cases: Vec<PairedCase> = if args.cases.is_empty() {
        CASES
            .iter()
            .map(|&(p_base, p_other, correlation)| PairedCase { p_base, p_other, correlation })
            .collect()
    } else {
        args.cases.iter().map(|c| parse_case(c)).collect::<anyhow::Result<_>>()?
    };
    let level = format!("{:.0}%", 100.0 * args.confidence);
    println!(
        "exact coverage of {level} paired difference intervals (miscoverage = 1 - coverage, nominal {:.3})\n",
        1.0 - args.confidence
    );
    println!(
        "| n | base | other | correlation | P(no discordant pair) | Newcombe coverage | Wald coverage | Newcombe mean width | Wald mean width |"
    );
    println!("| --- | --- | --- | --- | --- | --- | --- | --- | --- |");
    for &n in &args.n {
        for case in &cases {
            let newcombe =
                exact(PairedInterval::Newcombe, *case, n, args.confidence).map_err(anyhow::Error::msg)?;
            let wald = exact(PairedInterval::Wald, *case, n, args.confidence).map_err(anyhow::Error::msg)?;
            println!(
                "| {n} | {:.2} | {:.2} | {:.1} | {:.3} | {:.3} | {:.3} | {:.1} pts | {:.1} pts |",
                case.p_base,
                case.p_other,
                case.correlation,
                newcombe.no_discordant,
                newcombe.coverage,
                wald.coverage,
                100.0 * newcombe.mean_width,
                100.0 * wald.mean_width
            );
        }
    }
    Ok(())
}

/// What a simulated stream is: a rate, or paired outcomes with their discordant shares.
#[derive(Debug, Clone, Copy)]
enum Stream {
    Rate(f64),
    /// Trials only the other arm wins, and only the base wins (the rest tie, both won).
    Pairs {
        only_other: f64,
        only_base: f64,
    },
}

impl Stream {
    fn truth(self) -> f64 {
        match self {
            Stream::Rate(p) => p,
            Stream::Pairs { only_other, only_base } => only_other - only_base,
        }
    }

    fn name(self) -> String {
        match self {
            Stream::Rate(p) => format!("rate {p}"),
            Stream::Pairs { only_other, only_base } => format!(
                "difference {:+.2}, {:.0}% discordant",
                only_other - only_base,
                100.0 * (only_other + only_base)
            ),
        }
    }
}

/// The rates the issue names (near 0, 1/2, near 1) and paired differences with rare,
/// and with common, discordant pairs.
const STREAMS: [Stream; 6] = [
    Stream::Rate(0.01),
    Stream::Rate(0.5),
    Stream::Rate(0.99),
    Stream::Pairs { only_other: 0.01, only_base: 0.01 },
    Stream::Pairs { only_other: 0.03, only_base: 0.01 },
    Stream::Pairs { only_other: 0.3, only_base: 0.2 },
];

/// The first n (1-based) at which stream `k` of `stream` left the truth out, if any
/// up to `max_n`.
fn first_miss(kind: SequenceKind, stream: Stream, confidence: f64, seed: u64, max_n: u64) -> Option<u64> {
    let mut rng = Rng::new(seed);
    let truth = stream.truth();
    let holds = |i: Interval| i.lo <= truth && truth <= i.hi;
    match stream {
        Stream::Rate(p) => {
            let mut s = RateSequence::new(kind, confidence);
            (1..=max_n).find(|_| !holds(s.push(rng.chance(p))))
        }
        Stream::Pairs { only_other, only_base } => {
            let mut s = DifferenceSequence::new(kind, confidence);
            (1..=max_n).find(|_| {
                let u = rng.next_f64();
                let (base, other) = if u < only_other {
                    (false, true)
                } else if u < only_other + only_base {
                    (true, false)
                } else {
                    (true, true)
                };
                !holds(s.push(base, other))
            })
        }
    }
}

fn anytime(args: &Args) -> anyhow::Result<()> {
    if args.sequences == 0 || args.max_n == 0 {
        bail!("--sequences and --max-n must be positive");
    }
    let checkpoints: Vec<u64> = std::iter::successors(Some(100u64), |n| n.checked_mul(10))
        .take_while(|&n| n < args.max_n)
        .chain([args.max_n])
        .collect();
    let alpha = 1.0 - args.confidence;
    println!(
        "anytime miscoverage: the share of {} streams whose interval left the truth out at some n up to each \
         checkpoint (alpha {alpha:.3})\n",
        args.sequences
    );
    let head: Vec<String> = checkpoints.iter().map(|n| format!("n <= {n}")).collect();
    println!("| sequence | stream | {} | seconds |", head.join(" | "));
    println!("| --- | --- |{}", " --- |".repeat(checkpoints.len() + 1));
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get()) as u64;
    for &kind in &args.sequence {
        for stream in STREAMS {
            let started = std::time::Instant::now();
            // Streams split over the threads by index: the same misses on any count.
            let misses: Vec<Option<u64>> = std::thread::scope(|scope| {
                let handles: Vec<_> = (0..threads)
                    .map(|t| {
                        scope.spawn(move || {
                            (t..args.sequences)
                                .step_by(threads as usize)
                                .map(|k| {
                                    first_miss(
                                        kind,
                                        stream,
                                        args.confidence,
                                        derive_seed(args.seed, k),
                                        args.max_n,
                                    )
                                })
                                .collect::<Vec<_>>()
                        })
                    })
                    .collect();
                handles.into_iter().flat_map(|h| h.join().expect("a simulation thread panicked")).collect()
            });
            let cells: Vec<String> = checkpoints
                .iter()
                .map(|&n| {
                    let missed = misses.iter().filter(|m| m.is_some_and(|at| at <= n)).count();
                    format!("{:.4}", missed as f64 / args.sequences as f64)
                })
                .collect();
            println!(
                "| {} | {} | {} | {:.0} |",
                kind.name(),
                stream.name(),
                cells.join(" | "),
                started.elapsed().as_secs_f64()
            );
        }
    }
    Ok(())
}
