//! A closed loop for tests: ideal (or given) instrument → frames → `Core` → plant → next frame.

use gravity_ft::config::CoreConfig;
use gravity_ft::geometry::{pistons_to_opd, N_BASE, N_TEL};
use gravity_ft::instrument::{Instrument, Polarization};
use gravity_ft::rt::{Core, Frame, Telemetry};
use gravity_ft::sim::{add_noise, synthesize, Plant};
use num_complex::Complex64;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

pub const LAMBDA0: f64 = 2.2;

pub struct Loop {
    pub core: Core,
    pub plant: Plant,
    pub inst: Instrument,
    pub pixels: Vec<f32>,
    pub rng: ChaCha8Rng,
    pub rate: f64,
    pub n: u64,
    pub noise: bool,
    pub excess_f2: f64,
}

/// What one DIT of the loop produced.
pub struct Step {
    pub tm: Telemetry,
    /// OPD seen by the detector during this DIT (rad at λ0), atmosphere + actuators.
    pub opd: [f64; N_BASE],
}

impl Loop {
    pub fn new(cfg: CoreConfig, inst: Instrument, seed: u64, noise: bool) -> Loop {
        let core = Core::new(cfg.clone(), &inst).expect("core");
        let plant = Plant::new(cfg.piezo.taps, cfg.offload.delay_dit, cfg.lambda0_um);
        Loop {
            core,
            plant,
            pixels: vec![0.0; inst.npix()],
            inst,
            rng: ChaCha8Rng::seed_from_u64(seed),
            rate: cfg.rate_hz,
            n: 0,
            noise,
            excess_f2: cfg.pixels.excess_noise_f2,
        }
    }

    /// Ideal 6-channel instrument with a detector gain and background noise.
    pub fn noisy_instrument(gain: f64, sigma_adu: f64) -> Instrument {
        let mut inst = Instrument::ideal(6, Polarization::Combined, 1);
        inst.gain_adu_per_e = gain;
        inst.background_var
            .iter_mut()
            .for_each(|v| *v = sigma_adu * sigma_adu);
        inst
    }

    pub fn time(&self) -> f64 {
        self.n as f64 / self.rate
    }

    /// One DIT with atmospheric pistons `atm` (rad at λ0) and photons per beam `flux`.
    pub fn step(&mut self, atm: &[f64; N_TEL], flux: &[f64; N_TEL]) -> Step {
        let act = self.plant.actuator_phase();
        let mut total = [0.0; N_TEL];
        for t in 0..N_TEL {
            total[t] = atm[t] + act[t];
        }
        let opd = pistons_to_opd(&total);
        let vis = [Complex64::new(1.0, 0.0); N_BASE];
        synthesize(&self.inst, LAMBDA0, &opd, flux, &vis, &mut self.pixels);
        if self.noise {
            add_noise(&self.inst, self.excess_f2, &mut self.rng, &mut self.pixels);
        }
        let frame = Frame {
            time_s: self.time(),
            pixels: &self.pixels,
        };
        let tm = self.core.step(&frame).expect("step");
        self.plant.apply_telemetry(&tm);
        self.n += 1;
        Step { tm, opd }
    }
}

/// Atmospheric pistons: a random walk per beam (σ rad per DIT) on top of fixed offsets.
pub struct RandomWalk {
    pub p: [f64; N_TEL],
    step: Normal<f64>,
    rng: ChaCha8Rng,
}

impl RandomWalk {
    pub fn new(start: [f64; N_TEL], sigma_per_dit: f64, seed: u64) -> RandomWalk {
        RandomWalk {
            p: start,
            step: Normal::new(0.0, sigma_per_dit).unwrap(),
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    pub fn next(&mut self) -> [f64; N_TEL] {
        for t in 0..N_TEL {
            self.p[t] += self.step.sample(&mut self.rng);
        }
        self.p
    }
}

/// Residual phase of each baseline against the controller's set point (rad, not wrapped): the
/// OPD seen minus the modulation, the search offsets held since acquisition and the reference.
/// The phase-delay controller converges Φ to `Ref_Φ + M(u_GD + u_mod + u_search)` (Sect.
/// "sec:kalCommand"); `u_GD` is a multiple of 2π, so a fringe jump is a 2π step of this residual.
pub fn residual(s: &Step) -> [f64; N_BASE] {
    let mut offsets = [0.0; N_TEL];
    for t in 0..N_TEL {
        offsets[t] = s.tm.u_mod[t] + s.tm.u_search[t];
    }
    let m = pistons_to_opd(&offsets);
    let mut r = [0.0; N_BASE];
    for b in 0..N_BASE {
        r[b] = s.opd[b] - m[b] - s.tm.ref_phi[b];
    }
    r
}

/// Sustained 2π steps of a residual series: changes of more than π between the means of
/// consecutive blocks (a block mean is immune to single-DIT noise and modulation transients).
pub fn fringe_jumps(residuals: &[f64], block: usize) -> usize {
    let means: Vec<f64> = residuals
        .chunks(block)
        .filter(|c| c.len() == block)
        .map(|c| c.iter().sum::<f64>() / block as f64)
        .collect();
    means
        .windows(2)
        .filter(|w| (w[1] - w[0]).abs() > std::f64::consts::PI)
        .count()
}
