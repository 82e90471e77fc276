//! `gala-train scene ...`.

use std::path::PathBuf;

use crate::data::scene::scene_info;

/// Subcommands of `gala-train scene`.
#[derive(clap::Subcommand, Debug)]
pub enum Command {
    /// Print cameras, images (poses), point count, language features and labels found.
    Info {
        /// Scene dir, COLMAP sparse dir or transforms.json.
        #[arg(long)]
        scene: PathBuf,
        /// Print exactly the JSON (keys `cameras`, `images`, `points`, …) on stdout.
        #[arg(long)]
        json: bool,
    },
}

/// Runs `gala-train scene ...`.
pub fn run(cmd: Command) -> crate::Result<()> {
    match cmd {
        Command::Info { scene, json } => {
            let info = scene_info(&scene)?;
            if json {
                let s = serde_json::to_string_pretty(&info)
                    .map_err(|e| crate::Error::invalid(e.to_string()))?;
                println!("{s}");
                return Ok(());
            }
            println!("cameras: {}", info.cameras.len());
            for c in &info.cameras {
                let p: Vec<String> = c.params.iter().map(|v| format!("{v}")).collect();
                println!(
                    "  {} {} {}x{} [{}]",
                    c.id,
                    c.model,
                    c.width,
                    c.height,
                    p.join(", ")
                );
            }
            println!("images: {}", info.images.len());
            for i in &info.images {
                let m: Vec<String> = i
                    .world_to_camera
                    .iter()
                    .map(|r| format!("[{:.6}, {:.6}, {:.6}, {:.6}]", r[0], r[1], r[2], r[3]))
                    .collect();
                println!(
                    "  {} camera {} world_to_camera [{}]",
                    i.name,
                    i.camera_id,
                    m.join(", ")
                );
            }
            println!("points: {}", info.points);
            if !info.invalid.is_empty() {
                let v = &info.invalid;
                println!(
                    "invalid (non-finite or degenerate): {} cameras, {} images, {} points",
                    v.cameras, v.images, v.points
                );
            }
            match &info.language_features {
                Some(f) => println!(
                    "language features: {} of {} images ({})",
                    f.found,
                    f.found + f.missing,
                    f.dir
                ),
                None => println!("language features: none"),
            }
            match &info.labels {
                Some(l) => println!("labels: {} frames ({})", l.frames.len(), l.dir),
                None => println!("labels: none"),
            }
            Ok(())
        }
    }
}
