//! `prior train`: fit the mixture density prior to expert data (`common::prior_train`, the
//! one trainer, which the Python package's `train_prior` runs too): reads the expert files,
//! writes the model and the per-epoch NLLs to `<model>.nll.csv`.

use anyhow::{bail, Context, Result};
use common::domain::Domain;
use common::mdn::MdnConfig;
use common::prior_model::{DataSource, ExpertData, PriorModel};
use std::path::{Path, PathBuf};

/// The flags of `prior train`.
#[derive(clap::Args, Clone, Debug)]
pub struct TrainArgs {
    /// Expert data CSVs (task,sx,sy,ax,ay, optionally gx,gy), comma-separated: trained on their concatenation.
    #[arg(long, value_delimiter = ',', required = true)]
    pub data: Vec<PathBuf>,
    /// Continue training this model (same K, layers and width; its environment) instead of a
    /// fresh initialisation: one run from its weights, no restarts or mean warm-up; the new
    /// model's version is one higher.
    #[arg(long)]
    pub init: Option<PathBuf>,
    /// Domain of the data: gives the state scaling and is recorded in the model.
    #[arg(long, value_parser = common::cli::parse_domain)]
    pub domain: Domain,
    /// The domain of each --data file, comma-separated, in the same order (a portable prior,
    /// `--perception`, trained on several layouts); default: --domain for every file.
    #[arg(long, value_delimiter = ',', value_parser = common::cli::parse_domain)]
    pub data_domains: Vec<Domain>,
    /// Output model path; the per-epoch NLLs go to <out>.nll.csv beside it.
    #[arg(long)]
    pub out: PathBuf,
    /// How to train.
    #[command(flatten)]
    pub options: common::prior_train::TrainOptions,
}

/// The file beside `model` named `<model><suffix>`.
fn beside(model: &Path, suffix: &str) -> PathBuf {
    let mut name = model
        .file_name()
        .map(|n| n.to_os_string())
        .unwrap_or_default();
    name.push(suffix);
    model.with_file_name(name)
}

/// The per-epoch log's path: beside the model, `<model>.nll.csv`.
pub fn nll_log_path(model: &Path) -> PathBuf {
    beside(model, ".nll.csv")
}

/// With several restarts, every restart's curve: `<model>.nll_restarts.csv`.
pub fn restarts_log_path(model: &Path) -> PathBuf {
    beside(model, ".nll_restarts.csv")
}

/// Refuse data whose states are not in the domain's free region (wrong `--domain`).
pub(crate) fn check_states(data: &ExpertData, domain: &Domain, path: &Path) -> Result<()> {
    common::prior_train::check_states(data, domain, &path.display().to_string(), &|i| {
        format!("line {}", i + 2)
    })
}

/// The expert files, each checked against its domain (`domains[i]`, or the one domain),
/// concatenated in order, and what each was.
fn read_data(paths: &[PathBuf], domains: &[Domain]) -> Result<(ExpertData, Vec<DataSource>)> {
    if domains.len() != 1 && domains.len() != paths.len() {
        bail!(
            "--data-domains names {} domains for {} --data files: give one per file, in order",
            domains.len(),
            paths.len()
        );
    }
    let mut files = Vec::with_capacity(paths.len());
    for (i, path) in paths.iter().enumerate() {
        let d = ExpertData::read_csv(path)?;
        check_states(&d, &domains[i.min(domains.len() - 1)], path)?;
        files.push(d);
    }
    // The goals are kept when every file has them (a goal-conditioned prior's data).
    let goals = files.iter().all(|d| d.has_goals());
    let mut all = ExpertData::default();
    let mut sources = Vec::with_capacity(paths.len());
    for (path, d) in paths.iter().zip(files) {
        sources.push(DataSource {
            name: path
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default(),
            pairs: d.len(),
            hash: d.hash(),
        });
        for i in 0..d.len() {
            if goals {
                all.push_toward(d.task[i], d.states[i], d.actions[i], d.goals[i]);
            } else {
                all.push(d.task[i], d.states[i], d.actions[i]);
            }
        }
    }
    Ok((all, sources))
}

/// The `--init` model, refused unless it has the architecture `cfg` asks for and was trained
/// for `domain`'s environment.
fn load_init(path: &Path, domain: &Domain, cfg: &MdnConfig) -> Result<PriorModel> {
    let old = PriorModel::load(path)?;
    let (k, layers, width) = (
        old.mdn.components,
        old.train.config.hidden_layers,
        old.train.config.hidden_width,
    );
    if (k, layers, width) != (cfg.components, cfg.hidden_layers, cfg.hidden_width) {
        bail!(
            "--init {}: the model has K={k}, {layers} layers of width {width}, this training asks for K={}, {} layers of width {}; give the model's --components, --layers and --width, or train from scratch without --init",
            path.display(),
            cfg.components,
            cfg.hidden_layers,
            cfg.hidden_width
        );
    }
    if !old.domain.same_environment(domain) {
        bail!(
            "--init {}: the model was trained for another `{}` environment than --domain's `{}`; continue it on its own environment's data",
            path.display(),
            old.domain.name(),
            domain.name()
        );
    }
    Ok(old)
}

pub fn train(a: TrainArgs, bar: &indicatif::ProgressBar) -> Result<PriorModel> {
    let o = &a.options;
    o.check()?;
    let domains = if a.data_domains.is_empty() {
        vec![a.domain.clone()]
    } else {
        a.data_domains.clone()
    };
    let (data, sources) = read_data(&a.data, &domains)?;
    let data_name = a
        .data
        .iter()
        .map(|p| p.display().to_string())
        .collect::<Vec<_>>()
        .join(",");
    let cfg = MdnConfig {
        components: o.components,
        hidden_layers: o.layers,
        hidden_width: o.width,
        ..Default::default()
    };
    let init = a
        .init
        .as_deref()
        .map(|p| load_init(p, &a.domain, &cfg))
        .transpose()?;
    let trained = common::prior_train::train_prior_on(
        &data,
        sources,
        &domains,
        o,
        init.as_ref(),
        &data_name,
        &mut |done, total, r, tr, te| {
            bar.set_length(total);
            bar.set_position(done);
            bar.set_message(format!("restart {} train {tr:.4} test {te:.4}", r + 1));
        },
    )?;
    bar.finish_and_clear();
    let log_path = nll_log_path(&a.out);
    common::files::write_atomic(&log_path, trained.nll_log.as_bytes())
        .with_context(|| format!("writing {}", log_path.display()))?;
    if let Some(all_log) = &trained.restarts_log {
        let all = restarts_log_path(&a.out);
        common::files::write_atomic(&all, all_log.as_bytes())
            .with_context(|| format!("writing {}", all.display()))?;
    }
    trained.model.save(&a.out)?;
    Ok(trained.model)
}
