//! The study machinery end to end on the pendulum with tiny budgets (the
//! numbers are not the point: the files, their consistency and resuming are).

use std::collections::BTreeMap;
use std::path::Path;

use super::stats::median;
use super::*;
use crate::core::relations::{Kappa, Relation};

fn args(out: &Path, methods: &str, sigma: &str) -> StudyArgs {
    StudyArgs {
        system: "pendulum".into(),
        methods: Some(methods.split(',').map(String::from).collect()),
        seeds: Some(2),
        first_seed: Some(1),
        iterations: Some(2),
        sigma_kappa: Some(sigma.split(',').map(|s| s.parse().unwrap()).collect()),
        relation: Some(vec![Relation::Trapezoid]),
        out: out.to_path_buf(),
        threads: Some(2),
        horizon: Some(12),
        initial_rollouts: Some(1),
        policy_line_searches: Some(2),
        policy_evaluations: Some(4),
        train_line_searches: Some(8),
        train_evaluations: Some(16),
        // n = 12, 24: the second iteration's models are sparse (FITC).
        sparse_threshold: Some(20),
        inducing: Some(10),
        sparse_subset: Some(15),
        sparse_seed: None,
        no_sparse: false,
        fresh_starts: Some(1),
        summary_only: false,
        evaluation: Default::default(),
    }
}

fn quiet(_: &str) {}

fn mtimes(dir: &Path) -> BTreeMap<String, std::time::SystemTime> {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| {
            let e = e.unwrap();
            (
                e.file_name().to_string_lossy().into_owned(),
                e.metadata().unwrap().modified().unwrap(),
            )
        })
        .collect()
}

// Reference: the summary must be a faithful digest of the run files — its
// counts equal the runs', its medians lie within each iteration's min and
// max, its boxes are ordered — and a rerun must reuse every finished run
// (no file rewritten) while a deleted run is recomputed alone.
#[test]
fn smoke_study_writes_consistent_outputs_and_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("study");
    let a = args(&out, "standard,integral,derivative", "learned");
    let plan = StudyPlan::from_args(&a).unwrap();
    assert_eq!(plan.runs.len(), 6);
    let outcome = execute(&plan, &problem::BuiltinFactory, &quiet).unwrap();
    assert_eq!((outcome.ran, outcome.reused), (6, 0));
    let summary = summarise(&plan, &outcome);
    write_outputs(&plan, &outcome, &summary).unwrap();

    // Files.
    let runs_dir = out.join("runs");
    let names: Vec<String> = mtimes(&runs_dir).into_keys().collect();
    for m in ["standard-none", "integral-learned", "derivative-learned"] {
        for k in 1..=2 {
            assert!(names.contains(&format!("{m}-seed{k}.json")), "{names:?}");
        }
    }
    assert_eq!(names.len(), 6, "no temporary files left: {names:?}");
    for svg in ["cost_to_go.svg", "solved.svg"] {
        let text = std::fs::read_to_string(out.join(svg)).unwrap();
        assert!(text.starts_with("<svg") && text.trim_end().ends_with("</svg>"));
    }
    let fig = std::fs::read_to_string(out.join("cost_to_go.svg")).unwrap();
    for label in ["standard: actual", "integral (Σκ learned): predicted mean"] {
        assert!(fig.contains(label), "{label} missing from the figure");
    }
    let on_disk: Summary =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(on_disk, summary);

    // Consistency with the records.
    assert_eq!(summary.groups.len(), 3);
    for g in &summary.groups {
        assert_eq!(g.runs, 2);
        assert_eq!(g.iterations.len(), 2);
        let recs: Vec<&RunRecord> = outcome
            .records
            .iter()
            .filter(|r| r.method == g.method && r.sigma_kappa == g.sigma_kappa)
            .collect();
        assert_eq!(recs.len(), 2);
        // Twelve steps of a pendulum never break the numerics.
        assert!(g.failed.is_empty(), "{:?}", g.failed);
        assert!(
            recs.iter()
                .all(|r| r.error.is_none() && r.iterations.len() == 2)
        );
        // One fresh start: two starts recorded per iteration, the kept one
        // being the lower.
        for it in recs.iter().flat_map(|r| &r.iterations) {
            assert_eq!(it.start_values.len(), 2);
            let kept = it.start_values[it.chosen_start];
            assert!(it.start_values.iter().all(|v| kept <= *v));
        }
        // First solved iteration per seed, from the run files.
        assert_eq!(g.first_solved.len(), 2);
        for (seed, first) in &g.first_solved {
            let r = recs.iter().find(|r| r.seed == *seed).unwrap();
            let expect = r.iterations.iter().position(|i| i.solved).map(|p| p + 1);
            assert_eq!(*first, expect, "seed {seed}");
        }
        for (k, it) in g.iterations.iter().enumerate() {
            let vals: Vec<f64> = recs
                .iter()
                .filter_map(|r| r.iterations.get(k))
                .map(|i| i.actual_cost_to_go)
                .collect();
            assert_eq!(it.runs, vals.len());
            let solved = recs
                .iter()
                .filter_map(|r| r.iterations.get(k))
                .filter(|i| i.solved)
                .count();
            assert_eq!(it.solved, solved);
            assert!((it.solved_fraction - solved as f64 / 2.0).abs() < 1e-12);
            if vals.is_empty() {
                continue;
            }
            let (lo, hi) = vals
                .iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
                    (a.min(v), b.max(v))
                });
            let med = it.actual_median.unwrap();
            assert!(lo <= med && med <= hi, "{lo} ≤ {med} ≤ {hi}");
            let b = it.actual.as_ref().unwrap();
            assert!(b.min <= b.q1 && b.q1 <= b.median && b.median <= b.q3 && b.q3 <= b.max);
            assert_eq!((b.min, b.max), (lo, hi));
            assert!(it.predicted_median.is_some());
            // 12 steps per rollout: iteration k trains on (k + 1 − 1) · 12 … transitions.
            assert_eq!(it.training_set_size, Some(12.0 * (k + 1) as f64));
            // Costs are in [0, 1] per step, so a cost-to-go is in [0, H].
            assert!(hi <= 12.0 + 1e-9 && lo >= 0.0);
            assert!(it.predict_step_s_median.is_some_and(|t| t > 0.0));
            let per_iteration: Vec<f64> = recs
                .iter()
                .filter_map(|r| r.iterations.get(k))
                .map(|i| i.train_s + i.optimise_s + i.rollout_s)
                .collect();
            assert_eq!(it.iteration_s_median, median(&per_iteration));
            if g.method == "standard" {
                assert!(it.sigma_kappa_median.is_empty());
            } else {
                assert_eq!(it.sigma_kappa_median.len(), 1, "one pair on the pendulum");
            }
        }
    }

    // Resume: nothing is redone, no run file is rewritten.
    let before = mtimes(&runs_dir);
    let again = execute(&plan, &problem::BuiltinFactory, &quiet).unwrap();
    assert_eq!((again.ran, again.reused), (0, 6));
    assert_eq!(again.records, outcome.records);
    assert_eq!(mtimes(&runs_dir), before);

    // An interrupted study (one run missing) recomputes only that run, and
    // the same seed reproduces the same run.
    let victim = runs_dir.join("integral-learned-seed2.json");
    let old: RunRecord = serde_json::from_str(&std::fs::read_to_string(&victim).unwrap()).unwrap();
    std::fs::remove_file(&victim).unwrap();
    let partial = execute(&plan, &problem::BuiltinFactory, &quiet).unwrap();
    assert_eq!((partial.ran, partial.reused), (1, 5));
    let new: RunRecord = serde_json::from_str(&std::fs::read_to_string(&victim).unwrap()).unwrap();
    assert_eq!(new.iterations.len(), old.iterations.len());
    for (a, b) in new.iterations.iter().zip(&old.iterations) {
        assert_eq!(a.actual_cost_to_go, b.actual_cost_to_go);
        assert_eq!(a.predicted_cost_to_go, b.predicted_cost_to_go);
    }

    // Summary only: nothing runs, the finished runs are summarised.
    std::fs::remove_file(&victim).unwrap();
    let mut only = args(&out, "standard,integral,derivative", "learned");
    only.summary_only = true;
    let plan_only = StudyPlan::from_args(&only).unwrap();
    let o = execute(&plan_only, &problem::BuiltinFactory, &quiet).unwrap();
    assert_eq!((o.ran, o.reused, o.records.len()), (0, 5, 5));
    assert!(!victim.exists());
    let s = summarise(&plan_only, &o);
    let integral = s.groups.iter().find(|g| g.method == "integral").unwrap();
    assert_eq!(integral.runs, 1);

    // Other settings in the same directory are refused, not mixed in.
    let mut other = args(&out, "standard", "learned");
    other.iterations = Some(3);
    let plan3 = StudyPlan::from_args(&other).unwrap();
    assert!(execute(&plan3, &problem::BuiltinFactory, &quiet).is_err());
}

#[test]
fn sigma_kappa_options_parse_and_name_files() {
    assert_eq!("learned".parse::<Kappa>().unwrap(), Kappa::Learned);
    assert_eq!("x10".parse::<Kappa>().unwrap(), Kappa::Factor(10.0));
    assert_eq!("1e-8".parse::<Kappa>().unwrap(), Kappa::Variance(1e-8));
    for bad in ["x0", "x-1", "-1", "often", "xx"] {
        assert!(bad.parse::<Kappa>().is_err(), "{bad}");
    }
    let dir = tempfile::tempdir().unwrap();
    let plan = StudyPlan::from_args(&args(
        dir.path(),
        "standard,integral,derivative",
        "learned,x10",
    ))
    .unwrap();
    // standard once per seed; integral and derivative once per option.
    assert_eq!(plan.runs.len(), 2 * (1 + 2 + 2));
    let names: Vec<String> = plan.runs.iter().map(|r| r.file_name()).collect();
    assert!(names.contains(&"standard-none-seed1.json".to_string()));
    assert!(names.contains(&"derivative-x10-seed2.json".to_string()));
    let fixed = StudyPlan::from_args(&args(dir.path(), "integral", "1e-8")).unwrap();
    assert_eq!(fixed.runs[0].file_name(), "integral-fixed1e-8-seed1.json");
    assert!(StudyPlan::from_args(&args(dir.path(), "standard,magic", "learned")).is_err());
    let mut bad = args(dir.path(), "standard", "learned");
    bad.system = "acrobot".into();
    assert!(StudyPlan::from_args(&bad).is_err());
}

// Reference: `settings_unicycle.m` through `sim::unicycle`'s scenario — a
// unicycle study with no loop options runs PILCO's scenario (J = 10, N = 40,
// 150 evaluations per policy optimisation, 300 line searches per GP, FITC
// with 300 inducing inputs above 300 transitions, warm starts only); the
// pendulum keeps `pilcod study`'s generic defaults.
#[test]
fn unset_study_options_take_the_systems_scenario() {
    use clap::Parser;
    #[derive(Parser)]
    struct Cmd {
        #[command(flatten)]
        args: StudyArgs,
    }
    let plan = |system: &str| {
        let a = Cmd::try_parse_from(["study", system, "--out", "x"])
            .unwrap()
            .args;
        StudyPlan::from_args(&a).unwrap().settings
    };
    let u = plan("unicycle");
    assert_eq!(
        (u.initial_rollouts, u.iterations, u.fresh_starts),
        (10, 40, 0)
    );
    assert_eq!(u.policy_budget.max_evaluations, 150);
    assert_eq!(
        (
            u.train_budget.max_line_searches,
            u.train_budget.max_evaluations
        ),
        (300, 600)
    );
    let sp = u.sparse.unwrap();
    assert_eq!((sp.threshold, sp.inducing), (300, 300));
    let p = plan("pendulum");
    assert_eq!(
        (p.initial_rollouts, p.iterations, p.fresh_starts),
        (1, 10, 1)
    );
    assert_eq!(
        (
            p.policy_budget.max_line_searches,
            p.policy_budget.max_evaluations
        ),
        (50, 100)
    );
    assert_eq!(
        (
            p.train_budget.max_line_searches,
            p.train_budget.max_evaluations
        ),
        (100, 200)
    );
    assert_eq!(p.sparse, Some(SparseOptions::default()));
}

// The relation axis: each reconstructing method runs once per relation
// (named `<method>+<relation>` unless trapezoid, so earlier studies' files
// keep their names), the standard method once per seed; a relation named
// twice is refused.
#[test]
fn relations_multiply_the_reconstructing_runs_only() {
    let dir = tempfile::tempdir().unwrap();
    let mut a = args(dir.path(), "standard,integral", "learned");
    a.relation = Some(vec![
        Relation::Trapezoid,
        Relation::SemiImplicitEuler,
        Relation::from_name("learned").unwrap(),
    ]);
    let plan = StudyPlan::from_args(&a).unwrap();
    let names: Vec<String> = plan.runs.iter().map(|r| r.file_name()).collect();
    assert_eq!(
        names,
        vec![
            "standard-none-seed1.json",
            "integral-learned-seed1.json",
            "integral+semi_implicit_euler-learned-seed1.json",
            "integral+learned-learned-seed1.json",
            "standard-none-seed2.json",
            "integral-learned-seed2.json",
            "integral+semi_implicit_euler-learned-seed2.json",
            "integral+learned-learned-seed2.json",
        ]
    );
    let built = problem::experiment_spec(&plan.runs[2]);
    assert_eq!(built.relation, Relation::SemiImplicitEuler);
    a.relation = Some(vec![Relation::Euler, Relation::Euler]);
    let e = StudyPlan::from_args(&a).unwrap_err().to_string();
    assert!(e.contains("euler is given twice"), "{e}");
}

// One set of defaults: `pilcod study <system>` with no option given is
// exactly StudySpec::defaults (what POST /v1/studies fills absent options
// from), for every system; so the command line and the API cannot drift.
#[test]
fn the_command_line_adds_no_defaults_of_its_own() {
    use clap::Parser;
    #[derive(Parser)]
    struct Cmd {
        #[command(flatten)]
        args: StudyArgs,
    }
    for &system in crate::sim::SYSTEM_NAMES {
        let a = Cmd::try_parse_from(["study", system, "--out", "x"])
            .unwrap()
            .args;
        assert_eq!(
            StudySpec::from_args(&a).unwrap(),
            StudySpec::defaults(system).unwrap(),
            "{system}"
        );
    }
    assert!(StudySpec::defaults("acrobot").is_err());
}

// `--evaluation particles` reaches every run, each seeding its particles
// from its own seed as `pilcod experiment --seed S --evaluation particles`
// does (reference: `ExperimentArgs::parse_cli`); moment matching stays out
// of the run files' settings (older files stay equal) and an older spec
// without the field reads as moment matching.
#[test]
fn the_particle_evaluation_reaches_every_run_with_its_seed() {
    use crate::core::particles::PolicyEvaluation;
    use crate::experiment::ExperimentArgs;

    let dir = tempfile::tempdir().unwrap();
    let mut a = args(dir.path(), "standard,integral", "learned");
    a.evaluation.evaluation = Some("particles".into());
    a.evaluation.particles = Some(7);
    let plan = StudyPlan::from_args(&a).unwrap();
    assert_eq!(plan.runs.len(), 4);
    for run in &plan.runs {
        let seed = run.seed.to_string();
        let cli = ExperimentArgs::parse_cli(&[
            "pendulum",
            "--seed",
            &seed,
            "--evaluation",
            "particles",
            "--particles",
            "7",
        ])
        .unwrap();
        assert_eq!(run.evaluation(), cli.spec.evaluation, "seed {seed}");
        assert_eq!(run.loop_config().evaluation, cli.spec.evaluation);
        assert_eq!(
            problem::experiment_spec(run).evaluation,
            cli.spec.evaluation
        );
    }
    assert_ne!(plan.runs[0].evaluation(), plan.runs[2].evaluation());
    let settings = serde_json::to_value(&plan.settings).unwrap();
    assert_eq!(settings["evaluation"]["kind"], "particles", "{settings}");

    let mm = StudyPlan::from_args(&args(dir.path(), "standard", "learned")).unwrap();
    assert_eq!(
        mm.runs[0].loop_config().evaluation,
        PolicyEvaluation::MOMENT_MATCHING
    );
    let settings = serde_json::to_value(&mm.settings).unwrap();
    assert!(settings.get("evaluation").is_none(), "{settings}");

    let mut old = serde_json::to_value(StudySpec::from_args(&a).unwrap()).unwrap();
    old.as_object_mut().unwrap().remove("evaluation");
    let old: StudySpec = serde_json::from_value(old).unwrap();
    assert_eq!(old.evaluation, PolicyEvaluation::MOMENT_MATCHING);

    a.evaluation.evaluation = None;
    let e = StudyPlan::from_args(&a).unwrap_err().to_string();
    assert!(
        e.contains("--particles needs --evaluation particles"),
        "{e}"
    );
}
