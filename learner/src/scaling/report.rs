//! `learner scaling report`: scaling.json, scaling.md and scaling.png.

use anyhow::{bail, Context, Result};
use common::plot::{canvas, draw_err, draw_legend, OKABE_ITO};
use common::step_cost::CostKind;
use plotters::prelude::*;
use serde_json::Value;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use super::*;

pub(super) fn report(args: &ScalingReportArgs) -> Result<()> {
    let learner_bench = read_json_line(&args.learner_bench)?;
    let prior_bench = read_json_line(&args.prior_bench)?;
    let mut inputs = Inputs::from_benches(&learner_bench, &prior_bench)?;
    let machine_text = std::fs::read_to_string(&args.machine)
        .with_context(|| format!("cannot read {}", args.machine.display()))?;
    let machine: Vec<(String, String)> = machine_text
        .lines()
        .filter_map(|l| l.split_once('\t'))
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect();
    let cores: f64 = machine
        .iter()
        .find(|(k, _)| k == "nproc")
        .and_then(|(_, v)| v.trim().parse().ok())
        .context("the machine file has no nproc line")?;
    let mut by: BTreeMap<Cell, Measured> = BTreeMap::new();
    let dirs = crate::report::folders_holding(&args.runs, "cell.tsv", "the cells' folder")?;
    if dirs.is_empty() {
        bail!(
            "{} holds no measured cell (no */cell.tsv)",
            args.runs.display()
        );
    }
    for d in dirs {
        let m = load_cell(&d)?;
        by.insert(m.cell, m);
    }
    inputs.learner_ingest_s_per_step = by
        .values()
        .filter(|m| !m.cell.curve.training && m.cpu.learner > 0.0)
        .map(|m| m.cpu.learner)
        .min_by(|a, b| a.total_cmp(b));
    let inputs = inputs;
    let predicted = |m: &Measured| -> Option<Prediction> {
        let one = by.get(&Cell {
            curve: m.cell.curve,
            actors: 1,
        })?;
        Some(predict(
            one,
            m.cell.actors as f64,
            cores,
            1,
            args.tunnel_steps_per_s,
            &inputs,
        ))
    };
    let cells: Vec<CellJson> = by
        .values()
        .map(|m| {
            let p = predicted(m);
            CellJson {
                actors: m.cell.actors,
                envs: m.cell.curve.envs,
                kind: m.cell.curve.kind,
                cost_us: m.cell.curve.cost_us,
                training: m.cell.curve.training,
                steps_per_s: m.steps_per_s,
                updates_per_s: m.updates_per_s,
                predicted_steps_per_s: p.map(|p| p.steps_per_s),
                predicted_bound: p.map(|p| p.bound),
                load_1min: m.load_1min,
            }
        })
        .collect();
    let mut checks = vec![
        ratio_check(&by, curve("wait:1ms", 1, false), 4, 3.5),
        ratio_check(&by, curve("wait:1ms", 1, false), 8, 6.0),
        ratio_check(&by, curve("busy:100us", 1, false), 2, 1.7),
    ];
    checks.extend(flat_part_check(
        &by,
        cores,
        args.tunnel_steps_per_s,
        &inputs,
    ));

    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let png = args.out.join("scaling.png");
    plot(&png, &by, cores, args.tunnel_steps_per_s, &inputs)?;
    let md = markdown(&by, &machine, &checks, cores, args, &inputs, &learner_bench)?;
    common::files::write_atomic(&args.out.join("scaling.md"), md.as_bytes())?;
    let json = serde_json::json!({
        "cells": cells,
        "learner_bench_updates_per_s": inputs.learner_updates_per_s,
        "prior_bench_b64_ipc_samples_per_s": inputs.prior_samples_per_s[2].1,
        "checks": checks,
    });
    let line = serde_json::to_string(&json)?;
    common::files::write_atomic(&args.out.join("scaling.json"), line.as_bytes())?;
    tracing::info!(
        "wrote scaling.md, scaling.png and scaling.json in {}",
        args.out.display()
    );
    println!("{line}");
    Ok(())
}

#[allow(clippy::too_many_arguments)]
pub(super) fn markdown(
    by: &BTreeMap<Cell, Measured>,
    machine: &[(String, String)],
    checks: &[Check],
    cores: f64,
    args: &ScalingReportArgs,
    inputs: &Inputs,
    learner_bench: &Value,
) -> Result<String> {
    let mut md = String::new();
    writeln!(md, "| scaling run | |\n|---|---|")?;
    for (k, v) in machine {
        writeln!(md, "| {k} | {v} |")?;
    }
    writeln!(
        md,
        "\nModel inputs: `learner bench` {} updates/s (its `updates_per_cpu_s` {}); `prior bench` over IPC {} / {} / {} samples/s at 1 / 8 / 64 states per request; the learner's CPU per received step without training, at its busiest, {} µs; {} cores.\n",
        fmt(inputs.learner_updates_per_s),
        learner_bench["updates_per_cpu_s"].as_f64().map_or("?".into(), fmt),
        fmt(inputs.prior_samples_per_s[0].1),
        fmt(inputs.prior_samples_per_s[1].1),
        fmt(inputs.prior_samples_per_s[2].1),
        inputs
            .learner_ingest_s_per_step
            .map_or("?".into(), |s| format!("{:.1}", s * 1e6)),
        cores
    )?;
    writeln!(
        md,
        "**Criteria**\n\n| claim | measured | holds |\n|---|---|---|"
    )?;
    for c in checks {
        let holds = match c.holds {
            Some(true) => "yes",
            Some(false) => "**no**",
            None => "not measured",
        };
        writeln!(md, "| {} | {} | {holds} |", c.claim, c.measured)?;
    }
    writeln!(
        md,
        "\n**Every cell**\n\nsteps/s: the transitions the learner received over the window from the first actor's first step to the end of the run (the last of the actors' and the learner's exits); updates/s: the learner's updates over that window. CPU µs per step: from /proc/PID/schedstat of the learner, the prior and the actors. Model: the lowest cap, from the curve's one-actor cell (docs/scaling.md).\n"
    )?;
    writeln!(md, "| training | envs | step cost | actors | steps/s | updates/s | model steps/s (bound) | CPU µs/step learner / prior / actors | explore share | load average (1, 5, 15 min) |")?;
    writeln!(md, "|---|---|---|---|---|---|---|---|---|---|")?;
    // what the model predicts for `actors` on `hosts` hosts of `cores` cores, from a curve's
    // one-actor cell `one`, as the tables show it: steps/s (bound)
    let model = |one: &Measured, actors: f64, cores: f64, hosts: u32| {
        let p = predict(one, actors, cores, hosts, args.tunnel_steps_per_s, inputs);
        format!("{} ({})", fmt(p.steps_per_s), bound_name(p.bound))
    };
    // a curve's first three columns: training, envs, step cost
    let curve = |c: &Curve| {
        let training = if c.training { "on" } else { "off" };
        format!("{training} | {} | {}", c.envs, c.cost())
    };
    for m in by.values() {
        let c = &m.cell.curve;
        let one = by.get(&Cell {
            curve: *c,
            actors: 1,
        });
        let modelled = one.map_or("-".into(), |one| model(one, m.cell.actors as f64, cores, 1));
        writeln!(
            md,
            "| {} | {} | {} | {} | {} | {:.1} / {:.1} / {:.1} | {:.2} | {} |",
            curve(c),
            m.cell.actors,
            fmt(m.steps_per_s),
            fmt(m.updates_per_s),
            modelled,
            m.cpu.learner * 1e6,
            m.cpu.prior * 1e6,
            m.cpu.actors * 1e6,
            m.explore_fraction,
            m.load
        )?;
    }
    writeln!(
        md,
        "\n**On paper: more cores, more hosts**\n\nThe same model with each curve's one-actor figures, for as many actors as it takes: the plateau and what sets it. Several hosts: 64 cores each, every host but the learner's sending through one Zenoh tunnel of {} steps/s (docs/multihost.md).\n",
        fmt(args.tunnel_steps_per_s)
    )?;
    writeln!(
        md,
        "| training | envs | step cost | 2 cores | 16 cores | 64 cores | 4 hosts x 64 cores |"
    )?;
    writeln!(md, "|---|---|---|---|---|---|---|")?;
    for m in by.values().filter(|m| m.cell.actors == 1) {
        let at = |cores: f64, hosts: u32| model(m, f64::INFINITY, cores, hosts);
        writeln!(
            md,
            "| {} | {} | {} | {} | {} |",
            curve(&m.cell.curve),
            at(2.0, 1),
            at(16.0, 1),
            at(64.0, 1),
            at(64.0, 4)
        )?;
    }
    Ok(md)
}

pub(super) fn bound_name(b: Bound) -> &'static str {
    match b {
        Bound::Actors => "actors",
        Bound::Cores => "cores",
        Bound::Learner => "learner",
        Bound::Prior => "prior",
        Bound::Tunnel => "tunnel",
    }
}

/// steps/s against actors (log-log), training off and on side by side; one colour per step
/// cost (one environment copy per actor): measured points joined by lines, the model dashed.
pub(super) fn plot(
    path: &Path,
    by: &BTreeMap<Cell, Measured>,
    cores: f64,
    tunnel: f64,
    inputs: &Inputs,
) -> Result<()> {
    let root = canvas(path, (1400, 620))?;
    let panels = root.split_evenly((1, 2));
    let rates: Vec<f64> = by.values().map(|m| m.steps_per_s).collect();
    let lo = rates.iter().cloned().fold(f64::INFINITY, f64::min).max(1.0) / 1.5;
    // Room above the highest curve for the legend.
    let hi = rates.iter().cloned().fold(0.0, f64::max).max(lo * 2.0) * 10.0;
    let all_curves: Vec<Curve> = by
        .keys()
        .map(|c| c.curve)
        .filter(|c| c.envs == 1)
        .collect::<std::collections::BTreeSet<_>>()
        .into_iter()
        .collect();
    let mut colour_of: BTreeMap<(CostKind, u64), RGBColor> = BTreeMap::new();
    for c in &all_curves {
        let next = OKABE_ITO[colour_of.len() % OKABE_ITO.len()];
        colour_of.entry((c.kind, c.cost_us)).or_insert(next);
    }
    for (panel, training) in panels.iter().zip([false, true]) {
        let title = if training {
            "training on, 1 update per step"
        } else {
            "training off"
        };
        let mut chart = ChartBuilder::on(panel)
            .caption(
                format!("steps/s, {title} (dashed: model)"),
                ("sans-serif", 22),
            )
            .margin(14)
            .x_label_area_size(44)
            .y_label_area_size(80)
            .build_cartesian_2d(-0.15f64..3.15f64, (lo..hi).log_scale())
            .map_err(draw_err)?;
        chart
            .configure_mesh()
            .x_desc("actors (one environment copy each)")
            .y_desc("env steps/s")
            // x is log2(actors): ticks at 1, 2, 4, 8.
            .x_labels(4)
            .x_label_formatter(&|x| format!("{:.0}", 2f64.powf(*x)))
            .y_label_formatter(&|y| fmt(*y))
            .label_style(("sans-serif", 15))
            .draw()
            .map_err(draw_err)?;
        for curve in all_curves.iter().filter(|c| c.training == training) {
            let colour = colour_of[&(curve.kind, curve.cost_us)];
            let points: Vec<(f64, f64)> = by
                .values()
                .filter(|m| m.cell.curve == *curve)
                .map(|m| ((m.cell.actors as f64).log2(), m.steps_per_s))
                .collect();
            chart
                .draw_series(LineSeries::new(points.clone(), colour.stroke_width(2)))
                .map_err(draw_err)?
                .label(format!("step cost {}", curve.label()))
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(3))
                });
            chart
                .draw_series(points.iter().map(|&p| Circle::new(p, 5, colour.filled())))
                .map_err(draw_err)?;
            if let Some(one) = by.get(&Cell {
                curve: *curve,
                actors: 1,
            }) {
                let model: Vec<(f64, f64)> = (0..=30)
                    .map(|i| 2f64.powf(i as f64 / 10.0))
                    .map(|n| {
                        let p = predict(one, n, cores, 1, tunnel, inputs);
                        (n.log2(), p.steps_per_s)
                    })
                    .collect();
                chart
                    .draw_series(DashedLineSeries::new(model, 8, 6, colour.stroke_width(2)))
                    .map_err(draw_err)?;
            }
        }
        draw_legend(&mut chart, SeriesLabelPosition::UpperRight, 14)?;
    }
    root.present().map_err(draw_err)?;
    Ok(())
}
