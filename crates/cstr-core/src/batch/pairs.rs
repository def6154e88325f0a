//! Finding stereo pairs: two files, two folders matched by file name, a list file, or a folder in
//! a known benchmark layout (KITTI `image_2`/`image_3`, Middlebury `im0.png`/`im1.png` scenes,
//! Scene Flow `left`/`right`).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::bad_request;
use crate::{Error, Result};

/// One pair to run, with the name its outputs are called by.
#[derive(Debug, Clone, PartialEq)]
pub struct Pair {
    pub name: String,
    pub left: PathBuf,
    pub right: PathBuf,
}

/// What the `image` crate is built to decode here (PNG and JPEG).
const IMAGE_EXTENSIONS: [&str; 3] = ["png", "jpg", "jpeg"];

fn is_image(path: &Path) -> bool {
    path.is_file()
        && path
            .extension()
            .and_then(|e| e.to_str())
            .is_some_and(|e| IMAGE_EXTENSIONS.contains(&e.to_ascii_lowercase().as_str()))
}

fn stem(path: &Path) -> String {
    path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default()
}

/// Image files of a folder by file name, sorted.
fn images_by_name(dir: &Path) -> Result<BTreeMap<String, PathBuf>> {
    let entries = std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?;
    let mut images = BTreeMap::new();
    for entry in entries {
        let path = entry.map_err(|e| Error::io(dir, e))?.path();
        if is_image(&path) {
            images.insert(path.file_name().unwrap_or_default().to_string_lossy().into_owned(), path);
        }
    }
    Ok(images)
}

/// Pairs the images of two folders that have the same file name.
pub fn match_folders(left_dir: &Path, right_dir: &Path) -> Result<Vec<Pair>> {
    let (left, right) = (images_by_name(left_dir)?, images_by_name(right_dir)?);
    let pairs: Vec<Pair> = left
        .iter()
        .filter_map(|(name, l)| right.get(name).map(|r| Pair { name: stem(l), left: l.clone(), right: r.clone() }))
        .collect();
    if pairs.is_empty() {
        bad_request!(
            "{} and {}: no images with the same file name in both folders",
            left_dir.display(),
            right_dir.display()
        );
    }
    Ok(pairs)
}

/// A Middlebury scene folder holds `im0.png` (left) and `im1.png` (right).
fn middlebury_scene(dir: &Path) -> Option<Pair> {
    let (left, right) = (dir.join("im0.png"), dir.join("im1.png"));
    (left.is_file() && right.is_file()).then(|| Pair {
        name: dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "scene".into()),
        left,
        right,
    })
}

/// Pairs in one folder laid out as a benchmark.
pub fn from_layout(dir: &Path) -> Result<Vec<Pair>> {
    for (left, right) in [("image_2", "image_3"), ("left", "right")] {
        if dir.join(left).is_dir() && dir.join(right).is_dir() {
            return match_folders(&dir.join(left), &dir.join(right));
        }
    }
    if let Some(pair) = middlebury_scene(dir) {
        return Ok(vec![pair]);
    }
    let mut scenes: Vec<Pair> = std::fs::read_dir(dir)
        .map_err(|e| Error::io(dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_dir())
        .filter_map(|p| middlebury_scene(&p))
        .collect();
    scenes.sort_by(|a, b| a.name.cmp(&b.name));
    if scenes.is_empty() {
        bad_request!(
            "{}: no stereo layout recognised (expected image_2/ and image_3/, left/ and right/, or im0.png and im1.png scenes)",
            dir.display()
        );
    }
    Ok(scenes)
}

/// Reads a list file: one pair per line, `LEFT RIGHT` separated by whitespace; relative paths
/// are relative to the list's folder; blank lines and `#` comments are skipped.
pub fn from_list(list: &Path) -> Result<Vec<Pair>> {
    let text = std::fs::read_to_string(list).map_err(|e| Error::io(list, e))?;
    parse_list(&text, list)
}

/// [`from_list`] of a list file's text; `list` names it in errors and gives the folder relative
/// paths start from.
pub fn parse_list(text: &str, list: &Path) -> Result<Vec<Pair>> {
    let base = list.parent().unwrap_or(Path::new("."));
    let mut pairs = Vec::new();
    for (number, line) in text.lines().enumerate() {
        let line = line.split('#').next().unwrap_or_default().trim();
        if line.is_empty() {
            continue;
        }
        let fields: Vec<&str> = line.split_whitespace().collect();
        let [left, right] = fields.as_slice() else {
            bad_request!("{}:{}: expected `LEFT RIGHT`, got `{line}`", list.display(), number + 1);
        };
        let left = base.join(left);
        pairs.push(Pair { name: stem(&left), right: base.join(right), left });
    }
    if pairs.is_empty() {
        bad_request!("{}: the list holds no pairs", list.display());
    }
    Ok(pairs)
}

/// The pairs of the inputs `predict` and `cstr_rs.ray` take: one folder in a benchmark layout
/// ([`from_layout`]), a list file ([`from_list`]), two folders matched by file name
/// ([`match_folders`]), or two images (one pair, named by the left image).
pub fn find(inputs: &[PathBuf]) -> Result<Vec<Pair>> {
    match inputs {
        [dir] if dir.is_dir() => from_layout(dir),
        [list] if list.is_file() => from_list(list),
        [missing] => Err(Error::io(missing, std::io::ErrorKind::NotFound.into())),
        [left, right] if left.is_dir() && right.is_dir() => match_folders(left, right),
        [left, right] => Ok(from_paths([(left.clone(), right.clone())])),
        _ => bad_request!("expected a folder, a list file, two folders or two images, got {} paths", inputs.len()),
    }
}

/// Pairs given as `(left, right)` paths, each named by its left image.
pub fn from_paths(paths: impl IntoIterator<Item = (PathBuf, PathBuf)>) -> Vec<Pair> {
    paths.into_iter().map(|(left, right)| Pair { name: stem(&left), left, right }).collect()
}

/// Refuses a run whose inputs are not all there, before any time is spent on the others.
pub fn check_files_exist(pairs: &[Pair]) -> Result<()> {
    for path in pairs.iter().flat_map(|p| [&p.left, &p.right]) {
        if !path.is_file() {
            bad_request!("{}: no such image", path.display());
        }
    }
    Ok(())
}

/// Refuses two pairs with one name: their outputs would overwrite each other.
pub fn check_unique_names(pairs: &[Pair]) -> Result<()> {
    let mut seen = BTreeMap::new();
    for pair in pairs {
        if let Some(first) = seen.insert(pair.name.as_str(), &pair.left) {
            bad_request!("{} and {} both give outputs named `{}`", first.display(), pair.left.display(), pair.name);
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn temp_dir(tag: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("cstr-pairs-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    fn touch(path: &Path) {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(path, b"").unwrap();
    }

    #[test]
    fn kitti_layout_pairs_by_name() {
        let dir = temp_dir("kitti");
        for name in ["000001_10.png", "000002_10.png"] {
            touch(&dir.join("image_2").join(name));
        }
        touch(&dir.join("image_3/000002_10.png"));
        touch(&dir.join("image_3/notes.txt"));
        let pairs = from_layout(&dir).unwrap();
        assert_eq!(pairs.len(), 1);
        assert_eq!(pairs[0].name, "000002_10");
        assert_eq!(pairs[0].right, dir.join("image_3/000002_10.png"));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn middlebury_scenes_are_named_by_folder() {
        let dir = temp_dir("mb");
        for scene in ["Motorcycle", "Adirondack"] {
            touch(&dir.join(scene).join("im0.png"));
            touch(&dir.join(scene).join("im1.png"));
        }
        let names: Vec<String> = from_layout(&dir).unwrap().into_iter().map(|p| p.name).collect();
        assert_eq!(names, ["Adirondack", "Motorcycle"]);
        assert_eq!(from_layout(&dir.join("Motorcycle")).unwrap()[0].left, dir.join("Motorcycle/im0.png"));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn list_file_paths_are_relative_to_the_list() {
        let dir = temp_dir("list");
        let list = dir.join("pairs.txt");
        std::fs::write(&list, "# left right\na/l.png  b/r.png\n\n/abs/x.png /abs/y.png # comment\n").unwrap();
        let pairs = from_list(&list).unwrap();
        assert_eq!(pairs.len(), 2);
        assert_eq!((pairs[0].name.as_str(), &pairs[0].left), ("l", &dir.join("a/l.png")));
        assert_eq!(pairs[1].right, PathBuf::from("/abs/y.png"));
        std::fs::write(&list, "only-one.png\n").unwrap();
        let err = format!("{:#}", from_list(&list).unwrap_err());
        assert!(err.contains("pairs.txt:1"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn find_takes_a_folder_a_list_two_folders_or_two_images() {
        let dir = temp_dir("find");
        for side in ["image_2", "image_3"] {
            touch(&dir.join("kitti").join(side).join("000003_10.png"));
        }
        std::fs::write(dir.join("pairs.txt"), "kitti/image_2/000003_10.png kitti/image_3/000003_10.png\n").unwrap();
        let kitti = find(&[dir.join("kitti")]).unwrap();
        assert_eq!(find(&[dir.join("pairs.txt")]).unwrap(), kitti);
        assert_eq!(find(&[dir.join("kitti/image_2"), dir.join("kitti/image_3")]).unwrap(), kitti);
        let one = find(&[kitti[0].left.clone(), kitti[0].right.clone()]).unwrap();
        assert_eq!(one, kitti);
        assert!(matches!(find(&[dir.join("gone")]), Err(Error::Io { .. })));
        assert!(matches!(find(&[]), Err(Error::BadRequest(_))));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn duplicate_names_are_refused() {
        let pair = |l: &str| Pair { name: "x".into(), left: l.into(), right: "r".into() };
        assert!(check_unique_names(&[pair("a/x.png"), pair("b/x.png")]).is_err());
        assert!(check_unique_names(&[pair("a/x.png")]).is_ok());
    }
}
