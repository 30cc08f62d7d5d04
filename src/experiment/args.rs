//! `pilcod experiment`'s command line: an [`ExperimentSpec`] (each option
//! given, else [`ExperimentSpec::defaults`]) and what only the command line
//! has (where the report, plot and checkpoint go, and its threads).

use crate::core::particles::PolicyEvaluation;
use std::path::PathBuf;

use super::ExperimentSpec;
use crate::core::gp::sparse::SparseOptions;
use crate::core::optimize::Budget;
use crate::core::pilco::LoopConfig;
use crate::core::relations::{Kappa, Method, Relation};

/// A run of `pilcod experiment`: its settings and where its outputs go.
#[derive(Debug, Clone, PartialEq)]
pub struct ExperimentArgs {
    /// Everything that decides the run's numbers.
    pub spec: ExperimentSpec,
    /// Where to write the JSON report.
    pub report: Option<PathBuf>,
    /// Where to write the SVG plot.
    pub plot: Option<PathBuf>,
    /// Where to keep the run's checkpoint (written after every iteration;
    /// if it exists at the start, the run resumes from it).
    pub checkpoint: Option<PathBuf>,
    /// Threads the run's numerics may use ([`LoopConfig::threads`],
    /// `--threads`). Results do not depend on it.
    pub threads: usize,
}

impl ExperimentArgs {
    /// `spec` on one thread, writing nothing.
    pub fn new(spec: ExperimentSpec) -> Self {
        Self {
            spec,
            report: None,
            plot: None,
            checkpoint: None,
            threads: 1,
        }
    }

    /// Parses the words after `pilcod experiment`.
    pub fn parse_cli<S: AsRef<str>>(args: &[S]) -> anyhow::Result<Self> {
        use clap::Parser;
        let words = std::iter::once("pilcod experiment").chain(args.iter().map(|s| s.as_ref()));
        let c = Cli::try_parse_from(words)?;
        let d = ExperimentSpec::defaults(&c.system)?;
        let ds = d.sparse.unwrap_or_default();
        let spec = ExperimentSpec {
            method: c.method.unwrap_or(d.method),
            iterations: c.iterations.unwrap_or(d.iterations),
            seed: c.seed.unwrap_or(d.seed),
            horizon: c.horizon.or(d.horizon),
            initial_rollouts: c.initial_rollouts.unwrap_or(d.initial_rollouts),
            centres: c.centres.or(d.centres),
            policy_budget: Budget {
                max_line_searches: c
                    .policy_line_searches
                    .unwrap_or(d.policy_budget.max_line_searches),
                max_evaluations: c
                    .policy_evaluations
                    .unwrap_or(d.policy_budget.max_evaluations),
                ..d.policy_budget.clone()
            },
            train_budget: Budget {
                max_line_searches: c
                    .train_line_searches
                    .unwrap_or(d.train_budget.max_line_searches),
                ..d.train_budget.clone()
            },
            sigma_kappa: c.sigma_kappa.unwrap_or(d.sigma_kappa),
            relation: c.relation.unwrap_or_else(|| d.relation.clone()),
            sparse: (!c.no_sparse).then_some(SparseOptions {
                threshold: c.sparse_threshold.unwrap_or(ds.threshold),
                inducing: c.inducing.unwrap_or(ds.inducing),
                subset: c.sparse_subset.unwrap_or(ds.subset),
                seed: c.sparse_seed.unwrap_or(ds.seed),
                ..ds
            }),
            fresh_starts: c.fresh_starts.unwrap_or(d.fresh_starts),
            evaluation: c.evaluation.evaluation(c.seed.unwrap_or(d.seed))?,
            ..d
        };
        Ok(Self {
            spec,
            report: c.report,
            plot: c.plot,
            checkpoint: c.checkpoint,
            threads: c
                .threads
                .unwrap_or_else(crate::core::dynamics::training::available_cores)
                .max(1),
        })
    }

    /// The loop settings these arguments ask for.
    pub fn loop_config(&self) -> LoopConfig {
        self.spec.loop_config(self.threads)
    }
}

/// The command line of `pilcod experiment` (everything after the word).
/// Its options have no defaults of their own: an absent one is
/// [`ExperimentSpec::defaults`]'.
#[derive(Debug, clap::Parser)]
#[command(
    name = "pilcod experiment",
    about = "Run the PILCO learning loop on a simulated system"
)]
struct Cli {
    /// pendulum | pendulum-pilco | pendulum-euler | cartpole | unicycle |
    /// unicycle-offset
    system: String,
    /// standard | integral | derivative (default: standard).
    #[arg(long, value_parser = parse_method)]
    method: Option<Method>,
    /// Learning iterations (default: the system's scenario, else 10).
    #[arg(long)]
    iterations: Option<usize>,
    /// Seeds the simulator noise, the random rollouts and the initial
    /// policy (default: 1).
    #[arg(long)]
    seed: Option<u64>,
    /// Write the JSON report here.
    #[arg(long)]
    report: Option<PathBuf>,
    /// Write the SVG plot here.
    #[arg(long)]
    plot: Option<PathBuf>,
    /// Keep a checkpoint here after every iteration; if the file exists, the
    /// run resumes from it (and may be continued to more iterations).
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// Horizon in steps (default: the system's).
    #[arg(long)]
    horizon: Option<usize>,
    /// Random rollouts first (default: the system's scenario, else 1).
    #[arg(long)]
    initial_rollouts: Option<usize>,
    /// RBF centres (default: 20 pendulum, 10 cart-pole).
    #[arg(long)]
    centres: Option<usize>,
    /// Line searches per policy optimisation (default: the system's
    /// scenario, else 150).
    #[arg(long)]
    policy_line_searches: Option<u64>,
    /// Value-and-gradient evaluations per policy optimisation (default: the
    /// system's scenario, else 400).
    #[arg(long)]
    policy_evaluations: Option<u64>,
    /// Line searches per GP training (default: the system's scenario, else
    /// 150).
    #[arg(long)]
    train_line_searches: Option<u64>,
    /// Σ_κ of reconstructed states: `learned` (the default), a variance
    /// (e.g. 1e-8) or `x<factor>` (the learned variance inflated, e.g. x100).
    #[arg(long)]
    sigma_kappa: Option<Kappa>,
    /// Relation of each position–velocity pair: trapezoid (eq. 8, the
    /// default), semi_implicit_euler, euler, or learned (Δp = a Δt v + b Δt
    /// Δv fitted to the data).
    #[arg(long, value_parser = parse_relation)]
    relation: Option<Relation>,
    /// Go sparse (FITC) above this many transitions (default: the system's
    /// scenario, else 400).
    #[arg(long)]
    sparse_threshold: Option<usize>,
    /// Inducing inputs of the sparse model (default: the system's scenario,
    /// else 250).
    #[arg(long)]
    inducing: Option<usize>,
    /// Transitions the sparse model's hyperparameters are trained on
    /// (default: the system's scenario, else 400).
    #[arg(long)]
    sparse_subset: Option<usize>,
    /// Added to the run's seed to seed the sparse subset and inducing
    /// inputs (default 0).
    #[arg(long)]
    sparse_seed: Option<u64>,
    /// Always use the full GP.
    #[arg(long)]
    no_sparse: bool,
    /// Also optimise the policy from this many fresh random policies each
    /// iteration and keep the lowest predicted cost (0: PILCO's warm start
    /// only; default: the system's scenario, else 1).
    #[arg(long)]
    fresh_starts: Option<usize>,
    #[command(flatten)]
    evaluation: EvaluationArgs,
    /// Threads the run's numerics may use: GP outputs trained at once,
    /// policy starts (the warm start and the fresh ones) optimised at once,
    /// moment-matching pairs split (default: the cores). Results do not
    /// depend on it.
    #[arg(long, env = "PILCOD_THREADS")]
    threads: Option<usize>,
}

/// `--evaluation` and `--particles`, as `pilcod experiment` and `pilcod
/// study` take them.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct EvaluationArgs {
    /// How J is evaluated while the policy is optimised: moment-matching
    /// (PILCO, the default) or particles (J averaged over `--particles`
    /// trajectories sampled through the model with fixed random numbers,
    /// new ones each iteration; see `core::particles`).
    #[arg(long, value_parser = ["moment-matching", "particles"])]
    pub evaluation: Option<String>,
    /// Particles of `--evaluation particles` (default 50).
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..=100_000))]
    pub particles: Option<u64>,
    /// Moment matching's predicted policy sees the state through half the
    /// model's learned measurement-noise variance, as the plant's policy
    /// sees its sensor (the older PILCO `propagate.m`; off: PILCO's
    /// current code). Not with `--evaluation particles`, whose policy
    /// always sees the noise.
    #[arg(long)]
    pub policy_input_noise: bool,
}

impl EvaluationArgs {
    /// The evaluation asked for, its particles seeded by `seed`
    /// ([`ExperimentSpec::particle_evaluation`]); moment matching when none
    /// is. Fails on `--particles` without `--evaluation particles` and on
    /// `--policy-input-noise` with it.
    pub fn evaluation(&self, seed: u64) -> anyhow::Result<PolicyEvaluation> {
        Ok(match self.evaluation.as_deref() {
            Some("particles") if self.policy_input_noise => anyhow::bail!(
                "--policy-input-noise is for moment matching: particles always see the noise"
            ),
            Some("particles") => {
                ExperimentSpec::particle_evaluation(self.particles.map(|p| p as usize), seed)
            }
            _ if self.particles.is_some() => {
                anyhow::bail!("--particles needs --evaluation particles")
            }
            _ => PolicyEvaluation::MomentMatching {
                policy_input_noise: self.policy_input_noise,
            },
        })
    }
}

/// A relation by name (`--relation`): the core's own names.
pub fn parse_relation(s: &str) -> anyhow::Result<Relation> {
    Relation::from_name(s.trim()).ok_or_else(|| {
        anyhow::anyhow!(
            "unknown relation {s:?} (known: {})",
            Relation::NAMES.join(", ")
        )
    })
}

/// A learning loop's method by name (`--method`): standard, integral or
/// derivative.
pub fn parse_method(s: &str) -> anyhow::Result<Method> {
    let s = s.trim();
    Method::from_name(s).ok_or_else(|| {
        anyhow::anyhow!("unknown method {s:?} (known: standard, integral, derivative)")
    })
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    use super::*;
    use crate::sim::{self, Variant};

    // One set of defaults: `pilcod experiment <system>` with no option
    // given is exactly ExperimentSpec::defaults, for every system.
    #[test]
    fn the_command_line_adds_no_defaults_of_its_own() {
        for &system in sim::SYSTEM_NAMES {
            let a = ExperimentArgs::parse_cli(&[system]).unwrap();
            assert_eq!(
                a.spec,
                ExperimentSpec::defaults(system).unwrap(),
                "{system}"
            );
        }
        assert!(ExperimentArgs::parse_cli(&["acrobot"]).is_err());
    }

    // Reference: `settings_unicycle.m`'s J, N, opt.length, trainOpt and
    // induce, through `sim::unicycle`'s scenario: unset command-line options
    // take them for the unicycle, and stay the generic defaults for the
    // pendulum; an explicit option wins.
    #[test]
    fn unset_options_take_the_systems_scenario() {
        let u = ExperimentArgs::parse_cli(&["unicycle"]).unwrap().spec;
        assert_eq!(
            (u.initial_rollouts, u.iterations, u.fresh_starts),
            (10, 40, 0)
        );
        assert_eq!(u.policy_budget.max_evaluations, 150);
        assert_eq!(u.train_budget.max_line_searches, 300);
        let sp = u.sparse.unwrap();
        assert_eq!((sp.threshold, sp.inducing), (300, 300));
        let p = ExperimentArgs::parse_cli(&["pendulum"]).unwrap();
        assert!(p.threads >= 1 && p.loop_config().threads == p.threads);
        let t = ExperimentArgs::parse_cli(&["pendulum", "--threads", "3"]).unwrap();
        assert_eq!((t.threads, t.loop_config().threads), (3, 3));
        let d = ExperimentSpec::generic("pendulum");
        assert_eq!(ExperimentArgs::new(d.clone()).threads, 1);
        let p = p.spec;
        assert_eq!(
            (p.initial_rollouts, p.iterations, p.fresh_starts),
            (d.initial_rollouts, d.iterations, d.fresh_starts)
        );
        assert_eq!(
            (p.policy_budget, p.train_budget),
            (d.policy_budget, d.train_budget)
        );
        assert_eq!(p.sparse, Some(SparseOptions::default()));
        let o = ExperimentArgs::parse_cli(&[
            "unicycle",
            "--initial-rollouts",
            "1",
            "--iterations",
            "3",
            "--fresh-starts",
            "2",
            "--policy-evaluations",
            "20",
        ])
        .unwrap()
        .spec;
        assert_eq!(
            (o.initial_rollouts, o.iterations, o.fresh_starts),
            (1, 3, 2)
        );
        assert_eq!(o.policy_budget.max_evaluations, 20);
        let old = ExperimentArgs::parse_cli(&["unicycle-offset"])
            .unwrap()
            .spec;
        assert_eq!((old.initial_rollouts, old.iterations), (1, 10));
    }

    #[test]
    fn parses_the_documented_command_line() {
        let a = ExperimentArgs::parse_cli(&[
            "pendulum",
            "--method",
            "integral",
            "--iterations",
            "10",
            "--seed",
            "1",
            "--report",
            "out.json",
            "--plot",
            "out.svg",
        ])
        .unwrap();
        assert_eq!(a.spec.system, "pendulum");
        assert_eq!(a.spec.method, Method::Integral);
        assert_eq!(a.spec.iterations, 10);
        assert_eq!(a.report.as_deref(), Some(Path::new("out.json")));
        assert_eq!(a.plot.as_deref(), Some(Path::new("out.svg")));
        assert!(ExperimentArgs::parse_cli(&["pendulum", "--bogus"]).is_err());
        assert!(ExperimentArgs::parse_cli(&["pendulum", "--method", "sideways"]).is_err());
        let s = ExperimentArgs::parse_cli(&[
            "cartpole",
            "--sigma-kappa",
            "x100",
            "--relation",
            "euler",
            "--no-sparse",
            "--centres",
            "7",
        ])
        .unwrap()
        .spec;
        assert_eq!(
            (s.sigma_kappa, s.relation, s.sparse, s.centres),
            (Kappa::Factor(100.0), Relation::Euler, None, Some(7))
        );
        assert_eq!(
            sim::by_name("cartpole", Variant::Paper)
                .unwrap()
                .scenario()
                .iterations,
            Some(s.iterations)
        );
    }

    /// `--evaluation particles` reaches the loop, seeded by the run's seed;
    /// `--particles` alone is refused; the spec and the checkpoint identity
    /// of a particle run round-trip and differ from moment matching's (a
    /// moment-matching checkpoint does not resume a particle run).
    #[test]
    fn the_particle_evaluation_is_an_option_of_its_own() {
        use crate::core::particles::{ParticleOptions, PolicyEvaluation};
        let a = ExperimentArgs::parse_cli(&[
            "unicycle",
            "--evaluation",
            "particles",
            "--particles",
            "30",
            "--seed",
            "4",
        ])
        .unwrap();
        let want = PolicyEvaluation::Particles(ParticleOptions {
            particles: 30,
            seed: 4,
            observation_noise: true,
        });
        assert_eq!(a.spec.evaluation, want);
        assert_eq!(a.loop_config().evaluation, want);
        let v = serde_json::to_value(&a.spec).unwrap();
        assert_eq!(v["evaluation"]["kind"], "particles");
        assert_eq!(serde_json::from_value::<ExperimentSpec>(v).unwrap(), a.spec);
        let mm = ExperimentArgs::parse_cli(&["unicycle", "--seed", "4"]).unwrap();
        assert_eq!(mm.spec.evaluation, PolicyEvaluation::MOMENT_MATCHING);
        assert!(
            serde_json::to_value(&mm.spec)
                .unwrap()
                .get("evaluation")
                .is_none()
        );
        assert_ne!(mm.spec.identity(), a.spec.identity());
        let e = ExperimentArgs::parse_cli(&["unicycle", "--particles", "30"]).unwrap_err();
        assert!(e.to_string().contains("--evaluation particles"), "{e}");
        assert!(ExperimentArgs::parse_cli(&["unicycle", "--evaluation", "bogus"]).is_err());
    }

    /// `--policy-input-noise` reaches the loop as moment matching's option,
    /// round-trips through the spec (and only appears in it when set, so
    /// older spec files stay equal), changes the checkpoint identity, and
    /// is refused with particles.
    #[test]
    fn the_policy_input_noise_is_an_option_of_moment_matching() {
        use crate::core::particles::PolicyEvaluation;
        let a = ExperimentArgs::parse_cli(&["unicycle", "--policy-input-noise", "--seed", "4"])
            .unwrap();
        let want = PolicyEvaluation::MomentMatching {
            policy_input_noise: true,
        };
        assert_eq!(a.spec.evaluation, want);
        assert_eq!(a.loop_config().evaluation, want);
        let v = serde_json::to_value(&a.spec).unwrap();
        assert_eq!(v["evaluation"]["kind"], "moment_matching");
        assert_eq!(v["evaluation"]["policy_input_noise"], true);
        assert_eq!(serde_json::from_value::<ExperimentSpec>(v).unwrap(), a.spec);
        let mm = ExperimentArgs::parse_cli(&["unicycle", "--seed", "4"]).unwrap();
        assert_ne!(mm.spec.identity(), a.spec.identity());
        let e = ExperimentArgs::parse_cli(&[
            "unicycle",
            "--evaluation",
            "particles",
            "--policy-input-noise",
        ])
        .unwrap_err();
        assert!(e.to_string().contains("--policy-input-noise"), "{e}");
    }
}
