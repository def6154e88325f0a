//! `cstr-cli predict`: disparity (and occlusion, colour, depth, point cloud) for one pair or
//! for many (two folders, a benchmark folder, or a list file).

use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use clap::Args;
use cstr_core::batch::{
    Camera, JobPlan, NAME_PLACEHOLDER, OutputRequest, Pair, default_plan, pairs, run_in_flight, write_all,
};
use cstr_core::formats::png;
use cstr_core::{Model, load_image};

use super::ModelArgs;
use crate::failure::{bad_input, one_line};
use crate::progress;
use indicatif::ProgressBar;

const EXAMPLES: &str = "\
Examples:
  cstr-cli predict --weights cstr.safetensors left.png right.png --disparity disp.pfm
  cstr-cli predict --weights cstr.safetensors left.png right.png --disparity disp.png \\
      --occlusion occ.png --color disp_color.png
  cstr-cli predict --weights cstr.safetensors Motorcycle/ --calib Motorcycle/calib.txt \\
      --output-dir out --disparity '{name}.pfm' --depth '{name}_depth.pfm' --ply '{name}.ply'
  cstr-cli predict --weights cstr.safetensors image_2/000000_10.png image_3/000000_10.png \\
      --calib calib_cam_to_cam/000000.txt --disparity disp.pfm --depth depth.pfm   # metres
  cstr-cli predict --weights cstr.safetensors KITTI_2015/training --output-dir out --disparity '{name}.png'
  cstr-cli predict --weights cstr.safetensors --list pairs.txt --output-dir out
  cstr-cli predict --weights cstr.safetensors KITTI_2015/training --output-dir out --skip-existing   # resume
  cstr-cli predict --weights cstr.safetensors KITTI_2015/training --output-dir out --jobs 4 --threads 64

Formats by extension: disparity .pfm | .png (KITTI uint16, d*256) | .npy; occlusion .png | .pfm | .npy;
colour .png; depth .pfm | .npy; point cloud .ply. With several pairs, output paths are templates
under --output-dir in which {name} is the pair's name (default: --disparity '{name}.pfm'); the
folders they name (`disp/{name}.png`, `{name}/occ.png`) are made as needed. For one pair, an
output that cannot be written (its folder missing) is an error before any work.
A pair that fails (unreadable image, mismatched sizes) is reported and the others go on; the run
then lists the failures and exits with 2. --fail-fast stops at the first one instead (with
--jobs, the pairs already running finish).
With many pairs, --jobs N runs N pairs at once, each on --threads ÷ N threads; the files are the
same, byte for byte, whatever N. The default N is 1 where one pair uses the cores well (up to
16 threads on the native engine), and more on machines with more cores, as many as fit in
--max-memory.";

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
    /// Folder for the outputs of many pairs (created if missing, with the subfolders the
    /// output templates name)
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
    /// Calibration file giving focal length, baseline, doffs and principal point: a Middlebury
    /// calib.txt (depth in mm), or a KITTI calib_cam_to_cam.txt or calib.txt (the colour pair,
    /// P_rect_02/P_rect_03 or P2/P3; depth in m)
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
    /// Skip pairs whose outputs all exist already, so that a stopped run resumes where it was
    #[arg(long)]
    pub skip_existing: bool,
    /// With many pairs, stop at the first pair that fails (and check that every input exists
    /// before starting), instead of reporting it and going on with the others
    #[arg(long)]
    pub fail_fast: bool,
    /// With many pairs, run N pairs at once, each on --threads ÷ N threads (default: from the
    /// native engine's scaling with the thread count and the memory limit; 1 on the burn engine)
    #[arg(long, value_name = "N")]
    pub jobs: Option<usize>,
}

/// Where the pairs come from, and whether outputs are plain paths or templates.
enum Job {
    Single(Pair),
    Many(Vec<Pair>, PathBuf),
}

impl PredictArgs {
    fn camera(&self) -> Result<Option<Camera>> {
        Ok(Camera::from_options(self.calib.as_deref(), self.focal, self.baseline, self.doffs)?)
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

    /// How many pairs run at once on how many threads: `--jobs` (each job `threads ÷ jobs`
    /// threads), else [`default_plan`] at the size of the largest of the first pairs.
    fn plan(&self, threads: usize, pairs: &[&Pair]) -> Result<JobPlan> {
        match self.jobs {
            Some(0) => bad_input!("--jobs: the number of pairs at once must be at least 1"),
            Some(jobs) => Ok(JobPlan::split(threads, jobs, pairs.len())),
            None => {
                let largest = largest_size(&pairs[..pairs.len().min(SIZE_SAMPLE)]);
                Ok(default_plan(self.model.backend, threads, self.model.memory_limit(), largest, pairs.len()))
            }
        }
    }

    fn job(&self) -> Result<Job> {
        let many = |pairs: Vec<Pair>| -> Result<Job> {
            let Some(dir) = &self.output_dir else {
                bad_input!("several pairs need --output-dir");
            };
            pairs::check_unique_names(&pairs)?;
            if self.fail_fast {
                pairs::check_files_exist(&pairs)?;
            }
            Ok(Job::Many(pairs, dir.clone()))
        };
        if let Some(list) = &self.list {
            return many(pairs::from_list(list)?);
        }
        match self.inputs.as_slice() {
            [left, right] if self.output_dir.is_none() && !(left.is_dir() && right.is_dir()) => {
                Ok(Job::Single(Pair { name: String::new(), left: left.clone(), right: right.clone() }))
            }
            [_, _] => many(pairs::find(&self.inputs)?),
            [dir] if dir.is_dir() => many(pairs::find(&self.inputs)?),
            [other] => {
                bad_input!("{}: not a folder (give LEFT RIGHT images, or one benchmark folder)", other.display())
            }
            _ => bad_input!("no input: give LEFT RIGHT images, a folder, or --list FILE"),
        }
    }
}

/// How many pairs' image headers the default plan reads for the size of the largest: a
/// benchmark's images have one size or a few, and a long list should not wait on its headers.
const SIZE_SAMPLE: usize = 32;

/// The largest `(height, width)` of the left images of `pairs` (those whose header reads).
fn largest_size(pairs: &[&Pair]) -> (usize, usize) {
    pairs
        .iter()
        .filter_map(|pair| image::image_dimensions(&pair.left).ok())
        .map(|(w, h)| (h as usize, w as usize))
        .max_by_key(|&(h, w)| h * w)
        .unwrap_or((0, 0))
}

/// Runs one pair and writes its outputs.
fn predict_pair(model: &Model, pair: &Pair, request: &OutputRequest) -> Result<()> {
    let left = load_image(&pair.left)?;
    let right = load_image(&pair.right)?;
    let prediction = model.predict_normalized(&left, &right)?;
    let left_rgb =
        if request.needs_left_colors() { Some(png::open(&pair.left, "image")?.to_rgb8().into_raw()) } else { None };
    Ok(write_all(&request.render(&prediction, left_rgb.as_deref())?)?)
}

/// What became of the pairs of a batch.
#[derive(Default)]
struct BatchReport {
    done: usize,
    skipped: usize,
    /// The names of the pairs that failed, in the pairs' order (each reason is reported as it
    /// happens).
    failed: Vec<String>,
    /// How the pairs ran: how many at once, on how many threads each.
    plan: Option<JobPlan>,
}

impl BatchReport {
    fn summary(&self, load: Duration, run: Duration) -> String {
        let per_pair = if self.done == 0 { 0.0 } else { run.as_secs_f64() / self.done as f64 };
        let mut line = format!(
            "{} pair(s) in {:.2} s ({per_pair:.2} s/pair; loading the weights took {:.2} s)",
            self.done,
            run.as_secs_f64(),
            load.as_secs_f64()
        );
        if self.skipped > 0 {
            line += &format!("; {} skipped (outputs already there)", self.skipped);
        }
        if !self.failed.is_empty() {
            line += &format!("; {} failed", self.failed.len());
        }
        if let Some(plan) = self.plan.filter(|_| self.done + self.failed.len() > 0) {
            line += &format!("; {} at once on {} thread(s) each", plan.jobs, plan.threads_per_job);
        }
        line
    }
}

/// Splits off the pairs whose outputs all exist already (with `--skip-existing`): they need
/// no model, and the plan is made for the others.
fn pairs_to_run<'a>(pairs: &'a [Pair], dir: &Path, request: &OutputRequest, skip_existing: bool) -> Vec<&'a Pair> {
    pairs.iter().filter(|pair| !(skip_existing && request.for_pair(dir, &pair.name).all_exist())).collect()
}

/// Runs `pairs`, `plan.jobs` at a time; a pair that fails is recorded and the others go on,
/// unless `fail_fast`. The bar advances as each pair finishes.
fn run_many(
    model: &Model,
    pairs: &[&Pair],
    dir: &Path,
    request: &OutputRequest,
    plan: JobPlan,
    fail_fast: bool,
    bar: &ProgressBar,
) -> Result<BatchReport> {
    let mut report = BatchReport { plan: Some(plan), ..BatchReport::default() };
    let (mut failed, mut first_error) = (Vec::new(), None);
    let work = |pair: &&Pair| {
        bar.set_message(pair.name.clone());
        let outputs = request.for_pair(dir, &pair.name);
        outputs
            .create_folders()
            .map_err(Into::into)
            .and_then(|()| predict_pair(model, pair, &outputs))
            .with_context(|| format!("pair `{}`", pair.name))
    };
    run_in_flight(pairs, plan, work, |index, done| {
        bar.inc(1);
        match done {
            Ok(()) => report.done += 1,
            Err(err) if fail_fast => {
                first_error.get_or_insert(err); // a pair in flight beside it may fail too
                return ControlFlow::Break(());
            }
            Err(err) => {
                bar.suspend(|| eprintln!("failed: {}", one_line(&err)));
                failed.push(index);
            }
        }
        ControlFlow::Continue(())
    })?;
    if let Some(err) = first_error {
        return Err(err);
    }
    failed.sort_unstable();
    report.failed = failed.into_iter().map(|index| pairs[index].name.clone()).collect();
    Ok(report)
}

/// How many failed pairs the last line names; every failure was reported as it happened.
const FAILED_NAMES_SHOWN: usize = 20;

fn listed(names: &[String]) -> String {
    let mut text = names[..names.len().min(FAILED_NAMES_SHOWN)].join(", ");
    if names.len() > FAILED_NAMES_SHOWN {
        text += ", …";
    }
    text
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
    match job {
        Job::Single(..) if args.skip_existing && request.all_exist() => {
            eprintln!("skipped: the outputs are already there");
            return Ok(());
        }
        Job::Single(..) => request.check_writable()?,
        Job::Many(..) => request.check_templates()?,
    }

    let threads = args.model.threads()?;
    match job {
        Job::Single(pair) => {
            let model = args.model.load_with_pool(threads)?;
            predict_pair(&model, &pair, &request)
        }
        Job::Many(pairs, dir) => {
            let todo = pairs_to_run(&pairs, &dir, &request, args.skip_existing);
            let plan = args.plan(threads, &todo)?;
            let started = Instant::now();
            let model = args.model.load_with_pool(plan.threads_per_job)?;
            let load_time = started.elapsed();
            std::fs::create_dir_all(&dir).with_context(|| format!("{}: cannot create output folder", dir.display()))?;
            let bar = progress::bar(pairs.len(), "predict");
            bar.inc((pairs.len() - todo.len()) as u64);
            let run_started = Instant::now();
            let mut report = run_many(&model, &todo, &dir, &request, plan, args.fail_fast, &bar)?;
            bar.finish_and_clear();
            report.skipped = pairs.len() - todo.len();
            eprintln!("{}", report.summary(load_time, run_started.elapsed()));
            if !report.failed.is_empty() {
                bad_input!("{} of {} pair(s) failed: {}", report.failed.len(), pairs.len(), listed(&report.failed));
            }
            Ok(())
        }
    }
}
