//! PEOM (paper §3.2) against independent computations: with zero offsets it is plain bilinear projection with
//! max fusion plus the position encoding of the grid point; with a known offset the selected position is the
//! offset pixel lifted back to 3D at the view's depth.
#![allow(clippy::needless_range_loop)]

use go_n3rdet::config::{Fusion, PeomEncoding, VolumeConfig};
use go_n3rdet::geometry::Camera;
use go_n3rdet::geometry::camera::look_at;
use go_n3rdet::model::peom::PEOM_PE_FREQS;
use go_n3rdet::model::volume::{FEATURE_STRIDE, Volume, grid_points, positional_encoding, project};
use go_n3rdet::nn::{Ctx, ParamStore};
use go_n3rdet::{SeededRng, Tensor};
use nalgebra::Vector3;

fn setup(
    views: usize,
) -> (
    Volume,
    ParamStore<f64>,
    Vec<Camera>,
    Tensor<f64>,
    VolumeConfig,
) {
    setup_with(views, PeomEncoding::World)
}

fn setup_with(
    views: usize,
    encoding: PeomEncoding,
) -> (
    Volume,
    ParamStore<f64>,
    Vec<Camera>,
    Tensor<f64>,
    VolumeConfig,
) {
    let cfg = VolumeConfig {
        n_voxels: [4, 4, 4],
        voxel_size: [0.5, 0.5, 0.4],
        fusion: Fusion::Peom,
        max_offset: 5.0,
        offset_hidden: 8,
        peom_pool: Default::default(),
        peom_encoding: encoding,
        peom_offsets: true,
    };
    let (c, h, w) = (4, 6, 8);
    let mut store = ParamStore::new();
    let mut rng = SeededRng::new(1);
    let vol = Volume::new(&mut store, &mut rng, "volume", c, &cfg);
    let k = Camera::intrinsic_from(20.0, 20.0, 16.0, 12.0);
    let cams: Vec<Camera> = (0..views)
        .map(|i| Camera {
            intrinsic: k,
            cam_to_world: look_at(
                Vector3::new(-1.0 + 2.0 * i as f64, -3.0, 1.5),
                Vector3::new(0.0, 0.0, 0.4),
            ),
        })
        .collect();
    let feat = Tensor::<f64>::rand_uniform(&[views, c, h, w], -1.0, 1.0, &mut rng);
    (vol, store, cams, feat, cfg)
}

#[test]
fn zero_offsets_equal_bilinear_projection_with_max_fusion() {
    let (vol, store, cams, feat, cfg) = setup(2);
    let origin = [0.0, 0.0, 0.5];
    let ctx = Ctx::new(&store, true);
    let out = vol.forward(&ctx, &feat, &cams, origin);
    let off = out.offsets.as_ref().unwrap();
    assert!(
        off.data().iter().all(|&v| v == 0.0),
        "the zero-initialised output layer gives zero offsets"
    );
    // independent: project, sample every view bilinearly, max over the valid ones
    let pts = grid_points(origin, cfg.n_voxels, cfg.voxel_size);
    let n = pts.len();
    let proj = project(&pts, &cams, FEATURE_STRIDE);
    let uv = Tensor::<f64>::from_f64s(
        &proj.uv.iter().flatten().copied().collect::<Vec<_>>(),
        &[2, n, 2],
    );
    let sampled = feat.bilinear_sample(&uv); // (V, C, N)
    let pe = positional_encoding(
        &Tensor::from_f64s(&pts.iter().flatten().copied().collect::<Vec<_>>(), &[n, 3]),
        PEOM_PE_FREQS,
    );
    let enc = vol.peom.as_ref().unwrap().encode(&ctx, &pe); // (N, C)
    let (h, w) = (6.0, 8.0);
    let mut n_valid_voxels = 0;
    for j in 0..n {
        let valid: Vec<usize> = (0..2)
            .filter(|&v| {
                let [u, vv] = proj.uv[v * n + j];
                proj.z[v * n + j] > 0.0 && u >= 0.0 && vv >= 0.0 && u <= w - 1.0 && vv <= h - 1.0
            })
            .collect();
        assert_eq!(out.count[j] as usize, valid.len());
        n_valid_voxels += (!valid.is_empty()) as usize;
        for c in 0..4 {
            let want = if valid.is_empty() {
                0.0
            } else {
                valid
                    .iter()
                    .map(|&v| sampled.at(&[v, c, j]))
                    .fold(f64::NEG_INFINITY, f64::max)
                    + enc.at(&[j, c])
            };
            let got = out.features.data()[c * n + j];
            assert!(
                (got - want).abs() < 1e-12,
                "voxel {j} channel {c}: {got} vs {want}"
            );
        }
        // and p_s is the grid point itself
        for k in 0..3 {
            assert!((out.positions.at(&[j, k]) - pts[j][k]).abs() < 1e-9);
        }
    }
    assert!(
        n_valid_voxels > n / 4,
        "the cameras should see a good part of the grid ({n_valid_voxels}/{n})"
    );
}

#[test]
fn a_known_offset_lifts_to_the_expected_point() {
    let (vol, mut store, cams, feat, cfg) = setup(1);
    let (dx, dy) = (0.7, -0.4);
    let m = cfg.max_offset;
    store
        .set(
            "volume.peom.offset_mlp.2.bias",
            Tensor::from_f64s(&[(dx / m).atanh(), (dy / m).atanh()], &[2]),
        )
        .unwrap();
    let origin = [0.0, 0.0, 0.5];
    let out = vol.forward(&Ctx::new(&store, true), &feat, &cams, origin);
    let off = out.offsets.unwrap();
    assert!((off.at(&[0, 3, 0]) - dx).abs() < 1e-12 && (off.at(&[0, 3, 1]) - dy).abs() < 1e-12);
    let pts = grid_points(origin, cfg.n_voxels, cfg.voxel_size);
    let proj = project(&pts, &cams, FEATURE_STRIDE);
    let mut checked = 0;
    for j in 0..pts.len() {
        if out.count[j] == 0 {
            continue;
        }
        let [u, v] = proj.uv[j];
        let want = cams[0].unproject(
            FEATURE_STRIDE * (u + dx),
            FEATURE_STRIDE * (v + dy),
            proj.z[j],
        );
        for k in 0..3 {
            assert!((out.positions.at(&[j, k]) - want[k]).abs() < 1e-9);
        }
        // it moved off the grid point, by about the offset in the image plane
        let moved = ((out.positions.at(&[j, 0]) - pts[j][0]).powi(2)
            + (out.positions.at(&[j, 2]) - pts[j][2]).powi(2))
        .sqrt();
        assert!(moved > 1e-3);
        checked += 1;
    }
    assert!(checked > 5);
}

#[test]
fn relative_encoding_is_translation_invariant_and_world_encoding_is_not() {
    // move the whole scene (cameras and grid origin) by t: with positions encoded relative to the grid and the
    // voxel, PEOM's volume is the same up to rounding; with world metres it is not
    let t = Vector3::new(0.37, -0.21, 0.05);
    for (encoding, invariant) in [
        (PeomEncoding::Relative, true),
        (PeomEncoding::Off, true),
        (PeomEncoding::World, false),
    ] {
        let (vol, mut store, cams, feat, cfg) = setup_with(3, encoding);
        let w2 = Tensor::<f64>::randn(&[2, cfg.offset_hidden], 0.0, 0.3, &mut SeededRng::new(4));
        store.set("volume.peom.offset_mlp.2.weight", w2).unwrap();
        let ctx = Ctx::new(&store, true);
        let origin = [0.0, 0.0, 0.5];
        let a = vol.forward(&ctx, &feat, &cams, origin);
        let moved: Vec<Camera> = cams
            .iter()
            .map(|c| {
                let mut m = c.cam_to_world;
                for k in 0..3 {
                    m[(k, 3)] += t[k];
                }
                Camera {
                    intrinsic: c.intrinsic,
                    cam_to_world: m,
                }
            })
            .collect();
        let b = vol.forward(
            &ctx,
            &feat,
            &moved,
            [origin[0] + t.x, origin[1] + t.y, origin[2] + t.z],
        );
        assert!(a.count.iter().any(|&k| k > 0));
        let off = a.offsets.as_ref().unwrap().to_vec();
        assert!(
            off.iter().any(|v| v.abs() > 1e-3),
            "the offsets are not zero"
        );
        let diff = a
            .features
            .to_vec()
            .iter()
            .zip(b.features.to_vec())
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f64::max);
        if invariant {
            assert_eq!(a.count, b.count, "{encoding:?}");
            assert!(diff < 1e-9, "{encoding:?}: {diff}");
        } else {
            assert!(diff > 1e-3, "{encoding:?}: {diff}");
        }
    }
}
