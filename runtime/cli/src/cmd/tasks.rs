//! `lumos tasks`: list the built-in tasks.

use anyhow::Context;
use lumos_service::project::Project;
use lumos_service::task::TaskSpec;

/// Flags of `lumos tasks`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
}

/// Runs `lumos tasks`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let project = Project::discover(None).context("failed to locate the project")?;
    let tasks = TaskSpec::list(&project.tasks_dir()).context("failed to list tasks")?;
    if args.json {
        let v: Vec<_> = tasks
            .iter()
            .map(|t| serde_json::json!({
                "name": t.name, "family": t.family, "source": t.source,
                "obs_dim": t.obs_dim, "source_obs_dim": t.source_obs_dim, "act_dim": t.act_dim,
                "description": t.description,
            }))
            .collect();
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    println!("{:<24} {:<8} {:<24} {:>5} {:>5} {:>4}  description", "task", "family", "source", "d_T", "d_S", "d_A");
    for t in &tasks {
        println!("{:<24} {:<8} {:<24} {:>5} {:>5} {:>4}  {}", t.name, t.family, t.source, t.obs_dim, t.source_obs_dim, t.act_dim, t.description);
    }
    Ok(())
}
