//! `sar mission`: fly the default mission against the bundled SITL (the main job).

use anyhow::Context;
use flight::cli::FlyArgs;
use flight::onboard::FlightSummary;
use launcher::altitude_eval::AltitudeReport;
use launcher::launch::SitlProcess;
use std::path::{Path, PathBuf};

/// The command line of `sar mission`.
#[derive(Debug, Default, clap::Args)]
pub struct Args {
    #[command(flatten)]
    fly: FlyArgs,
    /// PX4 SITL instance (ports and system id shift with it).
    #[arg(short, long, default_value_t = 0)]
    instance: u8,
    /// Fault injection: the SITL's sensor publishers die at this simulated time, seconds.
    #[arg(long, value_name = "SECONDS")]
    kill_sensors_at: Option<f64>,
    /// Fly an autopilot that is already running (PX4 SIH: `scripts/px4_sih.sh`) instead
    /// of the bundled vehicle. The SITL child then only renders the sensors from the
    /// autopilot's ground truth on this link (`udpin:127.0.0.1:19410` for PX4 instance 0)
    /// and force-disarms it on contact; the flight process flies the autopilot on its
    /// offboard link (UDP 14540 + instance).
    #[arg(long, value_name = "URL")]
    follow: Option<String>,
}

/// Runs `sar mission`; false when the outcome is a failure (exit code 2).
///
/// # Errors
/// Bad input or a failed step, with its context.
pub fn run(args: Args) -> anyhow::Result<bool> {
    let Args {
        fly: args,
        instance,
        kill_sensors_at,
        follow,
    } = args;
    let (mut config, world) = flight::cli::load(&args)?;
    flight::onboard::guidance_of(&config)?;
    config.system_id = instance.saturating_add(1);
    config.mavlink_url = format!("udpin:127.0.0.1:{}", 14540 + u16::from(instance));
    let mut sitl_args = vec!["--instance".to_string(), instance.to_string()];
    if let Some(m) = &config.mission.map {
        sitl_args.push("--map".into());
        sitl_args.push(m.display().to_string());
    }
    if let Some(t) = kill_sensors_at {
        sitl_args.push("--kill-sensors-at".into());
        sitl_args.push(t.to_string());
    }
    if let Some(url) = &follow {
        sitl_args.push("--follow".into());
        sitl_args.push(url.clone());
    }
    // The SITL's ground truth, for the altitude evaluation; renamed after the log.
    std::fs::create_dir_all(&config.log_dir)
        .with_context(|| format!("log directory {}", config.log_dir.display()))?;
    let truth_tmp = config
        .log_dir
        .join(format!("truth-{}.csv", std::process::id()));
    sitl_args.push("--truth-log".into());
    sitl_args.push(truth_tmp.display().to_string());
    let sitl = SitlProcess::spawn(&sitl_args).context("starting the SITL process")?;
    eprintln!("sar: SITL started as process {}", sitl.id());
    let summary = flight::cli::fly(config, world.clone(), args.team_server);
    // Stopping the SITL closes its truth log.
    drop(sitl);
    let mut summary = summary?;
    // The flight process draws nothing; the plan view is drawn here, on the desk.
    let plan = plan_view(&world, &summary);
    summary.plot_path = plan.as_ref().map(|(_, svg)| svg.clone());
    let truth = summary.log_path.with_extension("truth.csv");
    let altitude = match std::fs::rename(&truth_tmp, &truth) {
        Ok(()) => {
            // An autopilot other than ours does not say "Crash" on MAVLink: the
            // SITL's contact count is the truth.
            if let Some(last) = sitl::truth_log::read(&truth)
                .ok()
                .and_then(|r| r.last().copied())
            {
                summary.collisions = summary.collisions.max(u64::from(last.crashes));
            }
            evaluate_altitude(&summary.log_path, &truth)
        }
        Err(e) => {
            eprintln!("sar: no truth log from the SITL: {e}");
            None
        }
    };
    let mut text = String::new();
    let mut json = serde_json::Map::new();
    if let Some((png, _)) = &plan {
        text.push_str(&format!("plot (PNG):     {}\n", png.display()));
    }
    json.insert(
        "plot_png_path".into(),
        plan.as_ref().map(|(p, _)| p.display().to_string()).into(),
    );
    if let Some((a, plot)) = &altitude {
        text.push_str(&a.render());
        if let Some((png, svg)) = plot {
            text.push_str(&format!(
                "altitude plot:  {} and {}\n",
                png.display(),
                svg.display()
            ));
        }
        json.insert("altitude".into(), a.to_json());
        json.insert(
            "altitude_plot_path".into(),
            plot.as_ref().map(|(_, p)| p.display().to_string()).into(),
        );
        json.insert(
            "altitude_plot_png_path".into(),
            plot.as_ref().map(|(p, _)| p.display().to_string()).into(),
        );
    }
    flight::cli::report(&summary, &text, json, args.summary_json.as_deref())
}

/// The paths of a plot's two files, PNG and SVG.
type PlotPaths = (PathBuf, PathBuf);

/// Evaluates the altitude of a flight against the truth; the plot (PNG and SVG) goes beside
/// the log.
fn evaluate_altitude(log: &Path, truth: &Path) -> Option<(AltitudeReport, Option<PlotPaths>)> {
    match launcher::altitude_eval::evaluate(log, truth) {
        Ok(r) => {
            let plot = r
                .plot()
                .and_then(|f| f.write(&log.with_extension("altitude")));
            let plot = plot
                .map_err(|e| eprintln!("sar: no altitude plot: {e}"))
                .ok();
            Some((r, plot))
        }
        Err(e) => {
            eprintln!("sar: no altitude evaluation: {e}");
            None
        }
    }
}

/// Draws the plan view of a flight (the map, the goals, the estimated track) beside its log,
/// PNG and SVG.
fn plan_view(world: &world::World, summary: &FlightSummary) -> Option<PlotPaths> {
    let title = format!("{} flight, {}", world.name, summary.guidance);
    plots::plan_view(world, &summary.loop_stats.track_ned_m, &title)
        .and_then(|f| f.write(&summary.log_path.with_extension("")))
        .map_err(|e| eprintln!("sar: no plan view: {e}"))
        .ok()
}
