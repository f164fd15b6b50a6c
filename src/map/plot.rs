//! `map plot`: a top-down PNG of a map (x east → right, y north → up): points coloured by their
//! RGB, camera centres with viewing directions, and a metric scale bar; or, with `--image`, one
//! reference photo with its keypoints, green where triangulated and red where not. Text uses the
//! built-in 3×5 pixel font of `crate::draw`.

use image::{Rgb, RgbImage};

use super::bundle::Map;
use crate::draw::{line, rect, text};

/// A "nice" scale-bar length (1, 2 or 5 × 10^k metres) near a fifth of the extent.
fn nice_length(extent_m: f64) -> f64 {
    let target = (extent_m / 5.0).max(1e-3);
    let p = 10f64.powf(target.log10().floor());
    [1.0, 2.0, 5.0, 10.0].into_iter().map(|m| m * p).rfind(|&l| l <= target).unwrap_or(p)
}

/// Renders the map; `size` is the longest image side in pixels.
pub fn render(map: &Map, size: u32) -> RgbImage {
    let size = size.clamp(200, 8000);
    // Extent: camera centres and the central 98 % of the points (outliers would squash the plot).
    let mut xs: Vec<f64> = map.point_xyz().iter().map(|p| p[0] as f64).collect();
    let mut ys: Vec<f64> = map.point_xyz().iter().map(|p| p[1] as f64).collect();
    xs.sort_by(f64::total_cmp);
    ys.sort_by(f64::total_cmp);
    let q = |v: &[f64], f: f64| if v.is_empty() { 0.0 } else { v[((v.len() - 1) as f64 * f) as usize] };
    let (mut x0, mut x1, mut y0, mut y1) = (q(&xs, 0.01), q(&xs, 0.99), q(&ys, 0.01), q(&ys, 0.99));
    for im in map.images() {
        x0 = x0.min(im.centre.x);
        x1 = x1.max(im.centre.x);
        y0 = y0.min(im.centre.y);
        y1 = y1.max(im.centre.y);
    }
    let pad = 0.05 * (x1 - x0).max(y1 - y0).max(1.0);
    let (x0, x1, y0, y1) = (x0 - pad, x1 + pad, y0 - pad, y1 + pad);
    let ppm = size as f64 / (x1 - x0).max(y1 - y0); // pixels per metre
    let (w, h) = (((x1 - x0) * ppm).ceil().max(200.0) as u32, ((y1 - y0) * ppm).ceil().max(200.0) as u32 + 40);
    let mut img = RgbImage::from_pixel(w, h, Rgb([255, 255, 255]));
    let to_px = |x: f64, y: f64| ((x - x0) * ppm, (y1 - y) * ppm);

    for (p, c) in map.point_xyz().iter().zip(map.point_rgb()) {
        let (u, v) = to_px(p[0] as f64, p[1] as f64);
        // Darken the colours a little so pale facades stay visible on white.
        let c = Rgb([(c[0] as u16 * 3 / 4) as u8, (c[1] as u16 * 3 / 4) as u8, (c[2] as u16 * 3 / 4) as u8]);
        rect(&mut img, u as i64 - 1, v as i64 - 1, 2, 2, c);
    }
    let arrow = (x1 - x0).max(y1 - y0) * 0.04;
    for im in map.images() {
        let (u, v) = to_px(im.centre.x, im.centre.y);
        let a = nalgebra::Vector2::new(im.axis.x, im.axis.y);
        if a.norm() > 1e-6 {
            let a = a.normalize() * arrow;
            line(&mut img, (u, v), to_px(im.centre.x + a.x, im.centre.y + a.y), 2, Rgb([30, 90, 220]));
        }
        rect(&mut img, u as i64 - 3, v as i64 - 3, 7, 7, Rgb([220, 30, 30]));
    }
    // Scale bar, bottom left, and a north arrow, top right.
    let len_m = nice_length(x1 - x0);
    let (bx, by) = (20.0, h as f64 - 20.0);
    let bl = len_m * ppm;
    line(&mut img, (bx, by), (bx + bl, by), 3, Rgb([0, 0, 0]));
    line(&mut img, (bx, by - 6.0), (bx, by + 2.0), 2, Rgb([0, 0, 0]));
    line(&mut img, (bx + bl, by - 6.0), (bx + bl, by + 2.0), 2, Rgb([0, 0, 0]));
    let label = if len_m >= 1000.0 { format!("{} km", len_m / 1000.0) } else { format!("{} m", len_m) };
    text(&mut img, bx as i64, by as i64 - 22, &label, 3, Rgb([0, 0, 0]));
    let nx = w as f64 - 30.0;
    line(&mut img, (nx, 60.0), (nx, 25.0), 3, Rgb([0, 0, 0]));
    line(&mut img, (nx, 25.0), (nx - 7.0, 35.0), 3, Rgb([0, 0, 0]));
    line(&mut img, (nx, 25.0), (nx + 7.0, 35.0), 3, Rgb([0, 0, 0]));
    text(&mut img, nx as i64 - 5, 5, "N", 3, Rgb([0, 0, 0]));
    img
}

/// Triangulated keypoints (green) and the others (red) drawn over the reference photo.
pub const TRIANGULATED: Rgb<u8> = Rgb([20, 200, 60]);
pub const UNTRIANGULATED: Rgb<u8> = Rgb([230, 40, 40]);

/// One reference (`photo`: its upright image at the camera's size) with its keypoints as 5×5
/// squares, coloured by whether they observe a 3D point; `None` when the map has no keypoints.
pub fn render_keypoints(map: &Map, image: usize, photo: &RgbImage) -> Option<RgbImage> {
    let k = map.image_keypoints(image)?;
    // Dim the photo so the markers stand out.
    let mut img = RgbImage::from_fn(photo.width(), photo.height(), |x, y| {
        let p = photo.get_pixel(x, y).0;
        Rgb([p[0] / 2, p[1] / 2, p[2] / 2])
    });
    let cam = map.camera_of(image);
    let (sx, sy) = (photo.width() as f64 / cam.width as f64, photo.height() as f64 / cam.height as f64);
    // Untriangulated first, so the triangulated ones are on top.
    for pass in [false, true] {
        for (xy, &q) in k.xy.iter().zip(k.points) {
            if (q != super::bundle::NO_POINT) == pass {
                let (u, v) = (xy[0] as f64 * sx, xy[1] as f64 * sy);
                rect(&mut img, u as i64 - 2, v as i64 - 2, 5, 5, if pass { TRIANGULATED } else { UNTRIANGULATED });
            }
        }
    }
    let tri = k.points.iter().filter(|&&q| q != super::bundle::NO_POINT).count();
    let label = format!("{} {} KEYPOINTS {} TRIANGULATED", map.images()[image].name.to_uppercase(), k.len(), tri);
    let y = img.height() as i64 - 30;
    rect(&mut img, 0, y, crate::draw::text_width(&label, 3) + 16, 30, Rgb([0, 0, 0]));
    text(&mut img, 8, y + 8, &label, 3, Rgb([255, 255, 255]));
    Some(img)
}

#[cfg(test)]
mod tests {
    #[test]
    fn renders_cameras_points_and_scale_bar() {
        let d = tempfile::tempdir().unwrap();
        crate::map::bundle::tests::tiny_contents().write(d.path()).unwrap();
        let map = crate::map::bundle::Map::load(d.path(), &Default::default()).unwrap();
        let img = super::render(&map, 400);
        let count = |c: [u8; 3]| img.pixels().filter(|p| p.0 == c).count();
        assert!(count([220, 30, 30]) >= 3 * 40, "three camera markers");
        assert!(count([30, 90, 220]) > 0, "viewing directions");
        assert!(count([0, 0, 0]) > 50, "scale bar and north arrow");
    }

    #[test]
    fn keypoints_are_coloured_by_triangulation() {
        let d = tempfile::tempdir().unwrap();
        crate::map::bundle::tests::tiny_contents().write(d.path()).unwrap();
        let map = crate::map::bundle::Map::load(d.path(), &Default::default()).unwrap();
        let photo = image::RgbImage::from_pixel(640, 480, image::Rgb([200, 200, 200]));
        let img = super::render_keypoints(&map, 0, &photo).unwrap();
        let count = |c: image::Rgb<u8>| img.pixels().filter(|p| **p == c).count();
        // Image 0: three triangulated keypoints and one not, 25 pixels each.
        assert_eq!((count(super::TRIANGULATED), count(super::UNTRIANGULATED)), (75, 25));
        assert_eq!(img.get_pixel(600, 300).0, [100, 100, 100], "the photo, dimmed");
    }

    #[test]
    fn nice_lengths() {
        assert_eq!(super::nice_length(300.0), 50.0);
        assert_eq!(super::nice_length(100.0), 20.0);
        assert_eq!(super::nice_length(9.0), 1.0);
    }
}
