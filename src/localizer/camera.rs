//! Which camera model a query is interpreted with: the caller's (in the upright image's pixels),
//! else one from EXIF (focal length, principal point at the centre).

use super::LocalizeError;
use crate::features::UprightImage;
use crate::pose::{Camera, CameraModel};
use crate::sensor::check_camera_size;

/// The query's camera for the upright image `img`.
pub fn query_camera(requested: Option<&Camera>, img: &UprightImage) -> Result<Camera, LocalizeError> {
    let (w, h) = (img.width, img.height);
    let camera = match requested {
        Some(c) => {
            let swapped = check_camera_size(c, w, h)?;
            // `sensor::validate` checked the model, size and parameters already.
            if swapped {
                swap_axes(c, w, h)?
            } else {
                c.clone()
            }
        }
        None => {
            let (f, _source) = img.exif.focal_px(w, h).ok_or_else(|| {
                LocalizeError::validation(
                    "camera",
                    "missing, and the image's EXIF has neither FocalLengthIn35mmFilm nor FocalLength with the sensor geometry",
                    "a camera {model, width, height, params} or an image with EXIF focal length",
                )
            })?;
            Camera::new(CameraModel::SimplePinhole, w, h, vec![f, w as f64 / 2.0, h as f64 / 2.0])
                .map_err(|e| LocalizeError::Internal(format!("EXIF camera: {e}")))?
        }
    };
    Ok(camera)
}

/// A camera given in sensor-native orientation (sides swapped). Which way the image was turned
/// is unknown here, so only cameras whose principal point is the image centre (within 1 px) and
/// whose distortion is radially symmetric are turned: for them both directions give the same
/// intrinsics. Anything else is refused rather than guessed.
fn swap_axes(c: &Camera, w: u32, h: u32) -> Result<Camera, LocalizeError> {
    let p = &c.params;
    let centred = |cx: f64, cy: f64| (cx - c.width as f64 / 2.0).abs() <= 1.0 && (cy - c.height as f64 / 2.0).abs() <= 1.0;
    let (cx_new, cy_new) = (w as f64 / 2.0, h as f64 / 2.0);
    let params = match c.model {
        CameraModel::SimplePinhole | CameraModel::SimpleRadial | CameraModel::Radial if centred(p[1], p[2]) => {
            let mut q = p.clone();
            q[1] = cx_new;
            q[2] = cy_new;
            q
        }
        CameraModel::Pinhole if centred(p[2], p[3]) => vec![p[1], p[0], cx_new, cy_new],
        CameraModel::Opencv if centred(p[2], p[3]) && p[6] == 0.0 && p[7] == 0.0 => {
            vec![p[1], p[0], cx_new, cy_new, p[4], p[5], 0.0, 0.0]
        }
        _ => {
            return Err(LocalizeError::validation(
                "camera.width/camera.height",
                format!("camera is {}x{} but the upright image is {w}x{h}, and its principal point or tangential distortion makes the rotation ambiguous", c.width, c.height),
                format!("a camera for the upright {w}x{h} image (after EXIF orientation)"),
            ))
        }
    };
    Camera::new(c.model, w, h, params).map_err(|e| LocalizeError::validation("camera.params", e.to_string(), "valid parameters"))
}
