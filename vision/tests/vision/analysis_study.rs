//! A reduced version of `vision analyze` (4 positions × 12 frames) with its invariants asserted.

use kgrl_vision::analysis::{run_analysis, table_csv, AnalysisConfig};

#[test]
fn the_correction_recovers_an_injected_extrinsic_error() {
    let config = AnalysisConfig { frames: 12, positions: 4, ..AnalysisConfig::default() };
    let report = run_analysis(&config, |_, _| {}).unwrap();
    println!("{}", kgrl_vision::analysis::table_text(&report));
    println!("{report:#?}");
    assert_eq!(report.rows.len(), 4);
    for r in &report.rows {
        assert_eq!(r.frames_rejected, 0, "position {} rejected frames", r.position);
        assert!((290.0..=750.0 + 1.0).contains(&r.d_cam_mm), "d_cam {}", r.d_cam_mm);
        // The injected ~7 mm offset dominates before correction and is gone after it.
        assert!(r.mpe_mm > 3.0, "position {}: MPE {} mm before correction", r.position, r.mpe_mm);
        assert!(r.corrected_mpe_mm < 1.0, "position {}: corrected MPE {} mm", r.position, r.corrected_mpe_mm);
        // Depth uncertainty dominates: the cloud is elongated along the viewing ray.
        assert!(
            r.ray_alignment_deg < 20.0,
            "position {}: principal axis {}° off the ray",
            r.position,
            r.ray_alignment_deg
        );
        // Precision is predicted by the reprojection covariance within a factor of 2.
        let ratio = r.sigma_mm / r.predicted_sigma_mm;
        assert!(
            (0.5..=2.0).contains(&ratio),
            "position {}: σ̃ {} vs predicted {}",
            r.position,
            r.sigma_mm,
            r.predicted_sigma_mm
        );
        assert!(r.dmax_mm >= r.sigma_mm);
    }
    assert!(report.recovery_translation_error_mm < 1.0, "{}", report.recovery_translation_error_mm);
    assert!(report.recovery_rotation_error_deg < 0.15, "{}", report.recovery_rotation_error_deg);
    let csv = table_csv(&report);
    assert!(csv.starts_with("position,d_cam_mm,mpe_mm,corrected_mpe_mm,sigma_mm,dmax_mm,ray_alignment_deg\n"));
    assert_eq!(csv.lines().count(), 5);
}
