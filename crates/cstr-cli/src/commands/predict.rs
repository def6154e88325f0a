//! `cstr-cli predict`: disparity (and occlusion, colour, depth, point cloud) for one pair or
//! for many (two folders, a benchmark folder, or a list file).

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use clap::Args;
use cstr_core::formats::{middlebury, png};
use cstr_core::{Model, load_image};

use super::ModelArgs;
use crate::failure::bad_input;
use crate::outputs::{NAME_PLACEHOLDER, OutputRequest, write_all};
use crate::pairs::{self, Pair};
use crate::pointcloud::Camera;
use crate::progress;

const EXAMPLES: &str = "\
Examples:
  cstr-cli predict --weights cstr.safetensors left.png right.png --disparity disp.pfm
  cstr-cli predict --weights cstr.safetensors left.png right.png --disparity disp.png \\
      --occlusion occ.png --color disp_color.png
  cstr-cli predict --weights cstr.safetensors Motorcycle/ --calib Motorcycle/calib.txt \\
      --output-dir out --disparity '{name}.pfm' --depth '{name}_depth.pfm' --ply '{name}.ply'
  cstr-cli predict --weights cstr.safetensors KITTI_2015/training --output-dir out --disparity '{name}.png'
  cstr-cli predict --weights cstr.safetensors --list pairs.txt --output-dir out

Formats by extension: disparity .pfm | .png (KITTI uint16, d*256) | .npy; occlusion .png | .pfm | .npy;
colour .png; depth .pfm | .npy; point cloud .ply. With several pairs, output paths are templates
under --output-dir in which {name} is the pair's name (default: --disparity '{name}.pfm').";

#[derive(Args, Debug)]
#[command(about = "Predict disparity and occlusion for stereo pairs", after_help = EXAMPLES)]
pub struct PredictArgs {
    #[command(flatten)]
    pub model: ModelArgs,
    /// LEFT RIGHT images, two folders matched by file name, or one folder in a benchmark layout
    /// (KITTI image_2/image_3, Middlebury im0.png/im1.png scenes, left/ and right/)
    #[arg(value_name = "INPUT", num_args = 0..=2)]
    pub inputs: Vec<PathBuf>,
    /// File with one `LEFT RIGHT` pair per line (paths relative to the file)
    #[arg(long, value_name = "FILE", conflicts_with = "inputs")]
    pub list: Option<PathBuf>,
    /// Folder for the outputs of many pairs (created if missing)
    #[arg(long, value_name = "DIR")]
    pub output_dir: Option<PathBuf>,
    /// Disparity output: .pfm, .png (KITTI uint16) or .npy
    #[arg(long, value_name = "OUT")]
    pub disparity: Option<PathBuf>,
    /// Occlusion output: .png (0/255), .pfm or .npy (probability)
    #[arg(long, value_name = "OUT")]
    pub occlusion: Option<PathBuf>,
    /// Write the occlusion PNG as probability×255 instead of thresholding at 0.5
    #[arg(long)]
    pub occlusion_prob: bool,
    /// Colourised disparity (.png, Turbo colormap; occluded pixels black)
    #[arg(long, value_name = "OUT.png")]
    pub color: Option<PathBuf>,
    /// Disparity shown as the end of the colormap (default: the largest visible disparity)
    #[arg(long, value_name = "PX")]
    pub max_disparity: Option<f32>,
    /// Depth map (.pfm or .npy; in the unit of the baseline), needs the camera
    #[arg(long, value_name = "OUT")]
    pub depth: Option<PathBuf>,
    /// Coloured point cloud (.ply), needs the camera
    #[arg(long, value_name = "OUT.ply")]
    pub ply: Option<PathBuf>,
    /// Middlebury calib.txt giving focal length, baseline, doffs and principal point
    #[arg(long, value_name = "calib.txt", conflicts_with_all = ["focal", "baseline", "doffs"])]
    pub calib: Option<PathBuf>,
    /// Focal length in pixels
    #[arg(long, requires = "baseline")]
    pub focal: Option<f64>,
    /// Baseline (depth comes out in its unit)
    #[arg(long, requires = "focal")]
    pub baseline: Option<f64>,
    /// x-difference of the two principal points, in pixels
    #[arg(long, default_value_t = 0.0)]
    pub doffs: f64,
}

/// Where the pairs come from, and whether outputs are plain paths or templates.
enum Job {
    Single(Pair),
    Many(Vec<Pair>, PathBuf),
}

impl PredictArgs {
    fn camera(&self) -> Result<Option<Camera>> {
        if let Some(calib) = &self.calib {
            return Ok(Some(Camera::from_calib(&middlebury::read_calib(calib)?)));
        }
        Ok(match (self.focal, self.baseline) {
            (Some(focal), Some(baseline)) => {
                if !(focal > 0.0 && baseline > 0.0) {
                    bad_input!("--focal and --baseline must be positive");
                }
                Some(Camera { focal, baseline, doffs: self.doffs, principal_point: None })
            }
            _ => None,
        })
    }

    fn request(&self, camera: Option<Camera>) -> OutputRequest {
        OutputRequest {
            disparity: self.disparity.clone(),
            occlusion: self.occlusion.clone(),
            occlusion_prob: self.occlusion_prob,
            color: self.color.clone(),
            max_disparity: self.max_disparity,
            depth: self.depth.clone(),
            ply: self.ply.clone(),
            camera,
        }
    }

    fn job(&self) -> Result<Job> {
        let many = |pairs: Vec<Pair>| -> Result<Job> {
            let Some(dir) = &self.output_dir else {
                bad_input!("several pairs need --output-dir");
            };
            pairs::check_unique_names(&pairs)?;
            pairs::check_files_exist(&pairs)?;
            Ok(Job::Many(pairs, dir.clone()))
        };
        if let Some(list) = &self.list {
            return many(pairs::from_list(list)?);
        }
        match self.inputs.as_slice() {
            [left, right] if left.is_dir() && right.is_dir() => many(pairs::match_folders(left, right)?),
            [left, right] if self.output_dir.is_some() => {
                let name = left.file_stem().unwrap_or_default().to_string_lossy().into_owned();
                many(vec![Pair { name, left: left.clone(), right: right.clone() }])
            }
            [left, right] => Ok(Job::Single(Pair { name: String::new(), left: left.clone(), right: right.clone() })),
            [dir] if dir.is_dir() => many(pairs::from_layout(dir)?),
            [other] => {
                bad_input!("{}: not a folder (give LEFT RIGHT images, or one benchmark folder)", other.display())
            }
            _ => bad_input!("no input: give LEFT RIGHT images, a folder, or --list FILE"),
        }
    }
}

/// Runs one pair and writes its outputs.
fn predict_pair(model: &Model, pair: &Pair, request: &OutputRequest) -> Result<()> {
    let left = load_image(&pair.left)?;
    let right = load_image(&pair.right)?;
    let prediction = model.predict_normalized(&left, &right)?;
    let left_rgb =
        if request.needs_left_colors() { Some(png::open(&pair.left, "image")?.to_rgb8().into_raw()) } else { None };
    write_all(&request.render(&prediction, left_rgb.as_deref())?)
}

fn summary(count: usize, load: Duration, run: Duration) -> String {
    let per_pair = if count == 0 { 0.0 } else { run.as_secs_f64() / count as f64 };
    format!(
        "{count} pair(s) in {:.2} s ({per_pair:.2} s/pair; loading the weights took {:.2} s)",
        run.as_secs_f64(),
        load.as_secs_f64()
    )
}

pub fn run(args: PredictArgs) -> Result<()> {
    let job = args.job()?;
    let camera = args.camera()?;
    let mut request = args.request(camera);
    if let Job::Many(..) = job
        && request.is_empty()
    {
        request.disparity = Some(PathBuf::from(format!("{NAME_PLACEHOLDER}.pfm")));
    }
    if request.is_empty() {
        bad_input!("nothing to write: give --disparity OUT (and/or --occlusion, --color, --depth, --ply)");
    }
    request.validate()?;
    if let Job::Many(..) = job {
        request.check_templates()?;
    }

    let started = Instant::now();
    let model = args.model.load()?;
    let load_time = started.elapsed();
    match job {
        Job::Single(pair) => predict_pair(&model, &pair, &request),
        Job::Many(pairs, dir) => {
            std::fs::create_dir_all(&dir).with_context(|| format!("{}: cannot create output folder", dir.display()))?;
            let bar = progress::bar(pairs.len(), "predict");
            let run_started = Instant::now();
            for pair in &pairs {
                bar.set_message(pair.name.clone());
                predict_pair(&model, pair, &request.for_pair(&dir, &pair.name))
                    .with_context(|| format!("pair `{}`", pair.name))?;
                bar.inc(1);
            }
            bar.finish_and_clear();
            eprintln!("{}", summary(pairs.len(), load_time, run_started.elapsed()));
            Ok(())
        }
    }
}
