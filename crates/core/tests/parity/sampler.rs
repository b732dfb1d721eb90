//! diffusion_policy SequenceSampler semantics: window indices, edge-copy padding, the split.
use diffpolicy_numpy_rng::Generator;
use diffpolicy::data::sampler::{create_indices, downsample_mask, get_val_mask, SampleWindow, SequenceSampler};

/// The windows diffusion_policy's `create_indices` gives, written out by hand from its loop.
fn dp_create_indices(ends: &[usize], h: i64, mask: &[bool], pb: i64, pa: i64) -> Vec<[i64; 4]> {
    let pb = pb.min(h - 1);
    let pa = pa.min(h - 1);
    let mut out = vec![];
    for i in 0..ends.len() {
        if !mask[i] {
            continue;
        }
        let start = if i > 0 { ends[i - 1] as i64 } else { 0 };
        let len = ends[i] as i64 - start;
        for idx in -pb..=(len - h + pa) {
            let bs = idx.max(0) + start;
            let be = (idx + h).min(len) + start;
            let so = bs - (idx + start);
            let eo = (idx + h + start) - be;
            out.push([bs, be, so, h - eo]);
        }
    }
    out
}

#[test]
fn window_counts_and_indices() {
    // Episodes of lengths 5, 3, 20, 1.
    let ends = [5usize, 8, 28, 29];
    let mask = [true; 4];
    let (h, pb, pa) = (4usize, 1usize, 2usize);
    let w = create_indices(&ends, h, &mask, pb, pa).unwrap();
    // Count per episode: L - H + pa + pb + 1 when positive.
    let expect: usize = [5i64, 3, 20, 1].iter().map(|&l| (l - h as i64 + pa as i64 + pb as i64 + 1).max(0) as usize).sum();
    assert_eq!(w.len(), expect);
    assert_eq!(w.len(), 5 + 3 + 20 + 1);
    let dp = dp_create_indices(&ends, h as i64, &mask, pb as i64, pa as i64);
    let ours: Vec<[i64; 4]> =
        w.iter().map(|w| [w.buffer_start, w.buffer_end, w.sample_start, w.sample_end].map(|v| v as i64)).collect();
    assert_eq!(ours, dp);
    // The first window of episode 0 starts one step before it.
    assert_eq!(w[0], SampleWindow { buffer_start: 0, buffer_end: 3, sample_start: 1, sample_end: 4 });
    // The last window of episode 0 runs two steps past its end.
    assert_eq!(w[4], SampleWindow { buffer_start: 3, buffer_end: 5, sample_start: 0, sample_end: 2 });
    // Episode 1 (rows 5..8, length 3 < H): windows padded before, then after.
    assert_eq!(w[5], SampleWindow { buffer_start: 5, buffer_end: 8, sample_start: 1, sample_end: 4 });
    assert_eq!(w[7], SampleWindow { buffer_start: 6, buffer_end: 8, sample_start: 0, sample_end: 2 });
    // Episode 3 (row 28, length 1): one window, padded on both sides.
    assert_eq!(w[28], SampleWindow { buffer_start: 28, buffer_end: 29, sample_start: 1, sample_end: 2 });

    // Masked episodes contribute nothing; pads are clamped to H - 1.
    let w2 = create_indices(&ends, h, &[false, false, true, false], 10, 10).unwrap();
    assert_eq!(w2.len(), dp_create_indices(&ends, h as i64, &[false, false, true, false], 10, 10).len());
    assert_eq!(w2.len(), 20 - 4 + 3 + 3 + 1);
    assert!(w2.iter().all(|w| w.buffer_start >= 8 && w.buffer_end <= 28));
}

#[test]
fn padding_copies_episode_edges() {
    // Two episodes, dim 2: row r holds (r, 10 r).
    let ends = [4usize, 10];
    let data: Vec<f32> = (0..10).flat_map(|r| [r as f32, 10.0 * r as f32]).collect();
    let s = SequenceSampler::new(&ends, 4, 1, 3, &[true, true]).unwrap();
    // Episode 0 (rows 0..4): idx from -1 to 3.
    assert_eq!(s.len(), (4 - 4 + 3 + 1 + 1) + (6 - 4 + 3 + 1 + 1));
    let first = s.sample_window(0, &data, 2);
    assert_eq!(first, vec![0.0, 0.0, 0.0, 0.0, 1.0, 10.0, 2.0, 20.0]);
    let last_of_ep0 = s.sample_window(4, &data, 2);
    assert_eq!(last_of_ep0, vec![3.0, 30.0, 3.0, 30.0, 3.0, 30.0, 3.0, 30.0]);
    // Episode 1 starts at row 4: its first window repeats row 4, never row 3.
    let first_ep1 = s.sample_window(5, &data, 2);
    assert_eq!(first_ep1, vec![4.0, 40.0, 4.0, 40.0, 5.0, 50.0, 6.0, 60.0]);
    let last = s.sample_window(s.len() - 1, &data, 2);
    assert_eq!(last, vec![9.0, 90.0, 9.0, 90.0, 9.0, 90.0, 9.0, 90.0]);
    // Generic over the element type (Push-T states are f64).
    let d64: Vec<f64> = data.iter().map(|&v| v as f64).collect();
    assert_eq!(s.sample_window(1, &d64, 2), vec![0.0, 0.0, 1.0, 10.0, 2.0, 20.0, 3.0, 30.0]);
    // Bad requests are errors.
    assert!(s.f_sample_window(s.len(), &data, 2).is_err());
    assert!(s.f_sample_window(0, &data[..4], 2).is_err());
}

#[test]
fn empty_and_invalid_layouts() {
    let e = SequenceSampler::new(&[], 4, 1, 1, &[]).unwrap_err().to_string();
    assert!(e.contains("no episodes"), "{e}");
    assert!(SequenceSampler::new(&[5, 3], 4, 1, 1, &[true, true]).is_err());
    assert!(SequenceSampler::new(&[5], 4, 1, 1, &[true, true]).is_err());
    assert!(SequenceSampler::new(&[5], 0, 0, 0, &[true]).is_err());
    // An episode shorter than the window with no padding yields no windows.
    assert!(SequenceSampler::new(&[2], 4, 0, 0, &[true]).unwrap().is_empty());
}

#[test]
fn val_split_sizes_and_determinism() {
    // n_val = min(max(1, round(n * ratio)), n - 1), Python rounding (half to even).
    for (n, ratio, want) in [(100, 0.02, 2), (10, 0.02, 1), (1, 0.5, 0), (2, 0.9, 1), (25, 0.1, 2), (35, 0.1, 4), (50, 0.0, 0)] {
        let m = get_val_mask(n, ratio, 42);
        assert_eq!(m.len(), n);
        assert_eq!(m.iter().filter(|&&v| v).count(), want, "n={n} ratio={ratio}");
    }
    assert!(get_val_mask(0, 0.1, 0).is_empty());
    assert_eq!(get_val_mask(100, 0.1, 42), get_val_mask(100, 0.1, 42));
    assert_ne!(get_val_mask(100, 0.1, 42), get_val_mask(100, 0.1, 43));

    let train: Vec<bool> = get_val_mask(200, 0.02, 42).iter().map(|v| !v).collect();
    let d = downsample_mask(&train, 90, 42);
    assert_eq!(d.iter().filter(|&&v| v).count(), 90);
    assert!(d.iter().zip(&train).all(|(d, t)| !d || *t), "downsampled episodes come from the train set");
    assert_eq!(downsample_mask(&train, 500, 42), train);
}

fn true_idx(m: &[bool]) -> Vec<usize> {
    m.iter().enumerate().filter(|(_, v)| **v).map(|(i, _)| i).collect()
}

/// Expected values printed by numpy 2.4.6 (the venv's), running diffusion_policy's
/// `get_val_mask` / `downsample_mask` and `np.random.default_rng(seed).choice(...)`.
#[test]
fn split_equals_numpy_default_rng() {
    let mut g = Generator::new(42);
    assert_eq!(g.choice_without_replacement(206, 4), vec![18, 90, 134, 157]);
    assert_eq!(Generator::new(42).choice_without_replacement(100, 2), vec![8, 77]);
    assert_eq!(Generator::new(0).choice_without_replacement(10, 3), vec![5, 6, 9]);
    assert_eq!(
        Generator::new(7).choice_without_replacement(1000, 20),
        vec![5, 54, 118, 131, 222, 282, 297, 467, 497, 569, 613, 672, 764, 795, 817, 822, 866, 882, 906, 926]
    );
    // Push-T lowdim: 206 episodes, val_ratio 0.02, max_train_episodes 90, seed 42.
    let val = get_val_mask(206, 0.02, 42);
    assert_eq!(true_idx(&val), vec![18, 90, 134, 157]);
    let train: Vec<bool> = val.iter().map(|v| !v).collect();
    let train = downsample_mask(&train, 90, 42);
    assert_eq!(
        true_idx(&train),
        vec![
            7, 9, 10, 11, 13, 16, 20, 25, 26, 27, 32, 33, 35, 42, 44, 50, 51, 56, 58, 60, 61, 63, 65, 67, 71, 73, 76,
            77, 78, 81, 84, 85, 86, 89, 91, 93, 94, 97, 98, 102, 103, 109, 110, 111, 112, 117, 118, 119, 120, 122,
            125, 126, 128, 129, 130, 131, 132, 135, 137, 138, 140, 141, 145, 148, 156, 158, 159, 160, 161, 163, 165,
            166, 167, 170, 172, 174, 176, 178, 179, 183, 184, 185, 188, 189, 192, 194, 195, 198, 200, 203
        ]
    );
    let val20 = get_val_mask(20, 0.1, 0);
    assert_eq!(true_idx(&val20), vec![12, 16]);
    let train20: Vec<bool> = val20.iter().map(|v| !v).collect();
    assert_eq!(true_idx(&downsample_mask(&train20, 5, 0)), vec![4, 5, 8, 9, 11]);
}

#[test]
fn numpy_rng_raw_outputs_and_tail_shuffle() {
    // `np.random.PCG64(seed).random_raw(k)` (numpy 2.4.6).
    let mut g = Generator::new(42);
    assert_eq!([g.next_u64(), g.next_u64(), g.next_u64()], [14276969152011380360, 8095878257575067585, 15838336090824644132]);
    let mut g = Generator::new((1 << 40) + 7);
    assert_eq!([g.next_u64(), g.next_u64()], [15307346044642009514, 4709548916763817589]);
    // pop > 10000 and size > pop // 50 takes numpy's tail-shuffle branch:
    // sorted(default_rng(3).choice(20000, 500, replace=False)).
    let r = Generator::new(3).choice_without_replacement(20_000, 500);
    assert_eq!(r.len(), 500);
    assert_eq!(&r[..5], &[22, 29, 94, 164, 176]);
    assert_eq!(&r[497..], &[19816, 19872, 19908]);
    assert_eq!(r.iter().sum::<usize>(), 4954475);
}

/// `source_row` names the data row that `sample_window` copies, for every row of every window
/// (padding included), so images can be gathered a few rows at a time.
#[test]
fn source_row_agrees_with_sample_window() {
    let ends = [5usize, 9, 20];
    let rows: Vec<usize> = (0..20).collect();
    let s = diffpolicy::data::sampler::SequenceSampler::new(&ends, 16, 1, 7, &[true, true, true]).unwrap();
    for i in 0..s.len() {
        let w = s.sample_window(i, &rows, 1);
        for (r, &want) in w.iter().enumerate() {
            assert_eq!(s.source_row(i, r).unwrap(), want, "window {i} row {r}");
        }
    }
    assert!(s.source_row(s.len(), 0).is_err());
}
