//! Coloured point clouds (binary little-endian PLY) from disparity and the camera.

use crate::formats::camera::Camera;

/// A PLY of one vertex per pixel with finite depth that is not occluded, coloured from `rgb`
/// (interleaved, same size as the disparity). Camera frame: x right, y down, z forward.
pub fn encode_ply(camera: &Camera, width: usize, disparity: &[f32], occluded: &[bool], rgb: &[u8]) -> Vec<u8> {
    let height = disparity.len() / width.max(1);
    let (cx, cy) = camera.principal_point.unwrap_or(((width as f64 - 1.0) / 2.0, (height as f64 - 1.0) / 2.0));
    let mut body = Vec::new();
    let mut count = 0usize;
    for (i, (&d, &occ)) in disparity.iter().zip(occluded).enumerate() {
        let z = camera.depth(d);
        if occ || !z.is_finite() {
            continue;
        }
        let (u, v) = ((i % width) as f64, (i / width) as f64);
        let x = ((u - cx) * z as f64 / camera.focal) as f32;
        let y = ((v - cy) * z as f64 / camera.focal) as f32;
        for coordinate in [x, y, z] {
            body.extend_from_slice(&coordinate.to_le_bytes());
        }
        body.extend_from_slice(&rgb[3 * i..3 * i + 3]);
        count += 1;
    }
    let header = format!(
        "ply\nformat binary_little_endian 1.0\ncomment cstr-cli point cloud\nelement vertex {count}\n\
         property float x\nproperty float y\nproperty float z\n\
         property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    );
    let mut out = header.into_bytes();
    out.extend_from_slice(&body);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ply_holds_back_projected_visible_points() {
        let camera = Camera { focal: 100.0, baseline: 10.0, doffs: 0.0, principal_point: Some((0.0, 0.0)) };
        // 2×2 image: pixel (1,0) d=50 → z = 10·100/50 = 20, x = 1·20/100 = 0.2; one occluded, one d=0
        let disparity = [f32::NAN, 50.0, 0.0, 25.0];
        let occluded = [false, false, false, true];
        let rgb = [0, 0, 0, 1, 2, 3, 0, 0, 0, 9, 9, 9];
        let ply = encode_ply(&camera, 2, &disparity, &occluded, &rgb);
        let text = String::from_utf8_lossy(&ply);
        assert!(text.contains("element vertex 1\n"), "{text}");
        let body = &ply[text.find("end_header\n").unwrap() + 11..];
        assert_eq!(body.len(), 15);
        assert_eq!(f32::from_le_bytes(body[0..4].try_into().unwrap()), 0.2);
        assert_eq!(f32::from_le_bytes(body[4..8].try_into().unwrap()), 0.0);
        assert_eq!(f32::from_le_bytes(body[8..12].try_into().unwrap()), 20.0);
        assert_eq!(&body[12..], &[1, 2, 3]);
        // without a principal point, the centre (0.5, 0.5) of the 2×2 image is used
        let centred = Camera { principal_point: None, ..camera };
        let ply = encode_ply(&centred, 2, &disparity, &occluded, &rgb);
        let body = &ply[ply.len() - 15..];
        assert_eq!(f32::from_le_bytes(body[0..4].try_into().unwrap()), 0.1);
        assert_eq!(f32::from_le_bytes(body[4..8].try_into().unwrap()), -0.1);
    }
}
