//! LR factors against diffusers' `get_scheduler` formulas, evaluated by hand.
use diffpolicy::nn::lr_schedule::{LrSchedule, LrScheduleKind};

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-12
}

#[test]
fn cosine_with_warmup() {
    let s = LrSchedule::from_name("cosine", 500, 10_500).unwrap();
    // LambdaLR: step 0 has factor 0; linear warmup.
    assert_eq!(s.lr_factor(0), 0.0);
    assert!(close(s.lr_factor(1), 1.0 / 500.0));
    assert!(close(s.lr_factor(250), 0.5));
    assert!(close(s.lr_factor(499), 499.0 / 500.0));
    // End of warmup: cos(0) = 1.
    assert!(close(s.lr_factor(500), 1.0));
    // Halfway through the cosine: 0.5; a quarter: (1 + cos(pi/4))/2.
    assert!(close(s.lr_factor(5_500), 0.5));
    assert!(close(s.lr_factor(3_000), 0.5 * (1.0 + (std::f64::consts::PI / 4.0).cos())));
    // Reaches 0 at the total.
    assert!(s.lr_factor(10_500).abs() < 1e-15);
    // Monotone decreasing after warmup.
    let mut prev = f64::INFINITY;
    for k in (500..=10_500).step_by(100) {
        let f = s.lr_factor(k);
        assert!(f <= prev && (0.0..=1.0).contains(&f), "step {k}: {f}");
        prev = f;
    }
}

#[test]
fn cosine_without_warmup_and_degenerate_totals() {
    let s = LrSchedule::new(LrScheduleKind::Cosine, 0, 100);
    assert!(close(s.lr_factor(0), 1.0));
    assert!(close(s.lr_factor(50), 0.5));
    // total <= warmup: diffusers' max(1, ·) denominators keep it finite.
    let d = LrSchedule::new(LrScheduleKind::Cosine, 10, 5);
    assert!(close(d.lr_factor(5), 0.5));
    assert!(d.lr_factor(10).is_finite());
}

#[test]
fn constant_and_constant_with_warmup() {
    let c = LrSchedule::from_name("constant", 0, 1000).unwrap();
    assert_eq!(c.lr_factor(0), 1.0);
    assert_eq!(c.lr_factor(999), 1.0);
    assert!(LrSchedule::from_name("constant", 10, 1000).is_err());
    let w = LrSchedule::from_name("constant_with_warmup", 4, 1000).unwrap();
    assert_eq!(w.lr_factor(0), 0.0);
    assert!(close(w.lr_factor(1), 0.25));
    assert!(close(w.lr_factor(3), 0.75));
    assert_eq!(w.lr_factor(4), 1.0);
    assert_eq!(w.lr_factor(100_000), 1.0);
}

#[test]
fn linear_and_unknown() {
    let l = LrSchedule::from_name("linear", 10, 110).unwrap();
    assert!(close(l.lr_factor(5), 0.5));
    assert!(close(l.lr_factor(10), 1.0));
    assert!(close(l.lr_factor(60), 0.5));
    assert_eq!(l.lr_factor(200), 0.0);
    let e = LrSchedule::from_name("cosine_with_restarts", 0, 10).unwrap_err().to_string();
    assert!(e.contains("cosine_with_restarts"), "{e}");
}
