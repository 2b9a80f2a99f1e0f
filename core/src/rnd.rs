//! Random Network Distillation (Burda et al., 2018), small and in plain f64 so that it
//! is deterministic and needs no runtime: a fixed random target network and a
//! predictor trained online (Adam) to match it. The predictor's error on an input is
//! its novelty: high for inputs unlike those it was trained on.
//!
//! Both networks are `out = W2 relu(W1 x + b1) + b2`, initialised like PyTorch's
//! `nn.Linear` (uniform in +-1/sqrt(fan_in)) from seeded streams.

use crate::rng::{Rng, derive_seed};

#[derive(Debug, Clone)]
struct Net {
    input: usize,
    hidden: usize,
    output: usize,
    /// W1 (hidden x input), b1, W2 (output x hidden), b2, flattened in that order.
    params: Vec<f64>,
}

impl Net {
    fn new(input: usize, hidden: usize, output: usize, rng: &mut Rng) -> Net {
        let mut params = Vec::with_capacity(hidden * input + hidden + output * hidden + output);
        let mut layer = |fan_in: usize, n: usize, params: &mut Vec<f64>| {
            let bound = 1.0 / (fan_in as f64).sqrt();
            params.extend((0..n).map(|_| rng.uniform(-bound, bound)));
        };
        layer(input, hidden * input, &mut params);
        layer(input, hidden, &mut params);
        layer(hidden, output * hidden, &mut params);
        layer(hidden, output, &mut params);
        Net { input, hidden, output, params }
    }

    fn offsets(&self) -> [usize; 4] {
        let w1 = 0;
        let b1 = w1 + self.hidden * self.input;
        let w2 = b1 + self.hidden;
        let b2 = w2 + self.output * self.hidden;
        [w1, b1, w2, b2]
    }

    /// Forward pass: writes the hidden pre-activations' ReLU into `h`, returns the output.
    fn forward(&self, x: &[f64], h: &mut [f64]) -> Vec<f64> {
        let [w1, b1, w2, b2] = self.offsets();
        let p = &self.params;
        for (j, hj) in h.iter_mut().enumerate() {
            let row = &p[w1 + j * self.input..w1 + (j + 1) * self.input];
            *hj = (p[b1 + j] + row.iter().zip(x).map(|(w, x)| w * x).sum::<f64>()).max(0.0);
        }
        (0..self.output)
            .map(|k| {
                let row = &p[w2 + k * self.hidden..w2 + (k + 1) * self.hidden];
                p[b2 + k] + row.iter().zip(h.iter()).map(|(w, h)| w * h).sum::<f64>()
            })
            .collect()
    }
}

/// RND novelty scores over inputs of a fixed size.
#[derive(Debug, Clone)]
pub struct Rnd {
    target: Net,
    predictor: Net,
    lr: f64,
    /// Adam moments and step count.
    m: Vec<f64>,
    v: Vec<f64>,
    t: i32,
    hidden_buf: Vec<f64>,
}

const BETA1: f64 = 0.9;
const BETA2: f64 = 0.999;
const ADAM_EPS: f64 = 1e-8;

impl Rnd {
    /// Networks `input -> hidden -> features`, the target from stream
    /// `derive_seed(seed, 0)` and the predictor from `derive_seed(seed, 1)`.
    pub fn new(input: usize, hidden: usize, features: usize, lr: f64, seed: u64) -> Rnd {
        let target = Net::new(input, hidden, features, &mut Rng::new(derive_seed(seed, 0)));
        let predictor = Net::new(input, hidden, features, &mut Rng::new(derive_seed(seed, 1)));
        let n = predictor.params.len();
        Rnd { target, predictor, lr, m: vec![0.0; n], v: vec![0.0; n], t: 0, hidden_buf: vec![0.0; hidden] }
    }

    pub fn input_dim(&self) -> usize {
        self.target.input
    }

    /// Mean squared difference between predictor and target outputs on `x`.
    pub fn novelty(&mut self, x: &[f64]) -> f64 {
        assert_eq!(x.len(), self.target.input, "RND input size");
        let t = self.target.forward(x, &mut self.hidden_buf);
        let p = self.predictor.forward(x, &mut self.hidden_buf);
        t.iter().zip(&p).map(|(t, p)| (p - t) * (p - t)).sum::<f64>() / t.len() as f64
    }

    /// One Adam step of the predictor on the mean novelty of `batch`; returns that mean
    /// before the step.
    pub fn train(&mut self, batch: &[Vec<f64>]) -> f64 {
        if batch.is_empty() {
            return 0.0;
        }
        let (loss, grad) = self.gradient(batch);
        self.t += 1;
        let (c1, c2) = (1.0 - BETA1.powi(self.t), 1.0 - BETA2.powi(self.t));
        for (i, g) in grad.into_iter().enumerate() {
            self.m[i] = BETA1 * self.m[i] + (1.0 - BETA1) * g;
            self.v[i] = BETA2 * self.v[i] + (1.0 - BETA2) * g * g;
            self.predictor.params[i] -= self.lr * (self.m[i] / c1) / ((self.v[i] / c2).sqrt() + ADAM_EPS);
        }
        loss
    }

    /// The mean novelty of `batch` and its gradient with respect to the predictor's
    /// parameters (backpropagation by hand).
    fn gradient(&self, batch: &[Vec<f64>]) -> (f64, Vec<f64>) {
        let net = &self.predictor;
        let [w1, b1, w2, b2] = net.offsets();
        let (input, hidden, output) = (net.input, net.hidden, net.output);
        let mut grad = vec![0.0; net.params.len()];
        let mut h = vec![0.0; hidden];
        let mut loss = 0.0;
        let n = (output * batch.len()) as f64;
        for x in batch {
            assert_eq!(x.len(), input, "RND input size");
            let t = self.target.forward(x, &mut h);
            let p = net.forward(x, &mut h);
            let mut dh = vec![0.0; hidden];
            for k in 0..output {
                let e = p[k] - t[k];
                loss += e * e / n;
                let g = 2.0 * e / n;
                grad[b2 + k] += g;
                for j in 0..hidden {
                    grad[w2 + k * hidden + j] += g * h[j];
                    dh[j] += g * net.params[w2 + k * hidden + j];
                }
            }
            for j in (0..hidden).filter(|&j| h[j] > 0.0) {
                grad[b1 + j] += dh[j];
                for i in 0..input {
                    grad[w1 + j * input + i] += dh[j] * x[i];
                }
            }
        }
        (loss, grad)
    }
}

/// The index of the largest score (the first of equals); `None` for no scores or a NaN.
pub fn argmax(scores: &[f64]) -> Option<usize> {
    if scores.iter().any(|s| s.is_nan()) {
        return None;
    }
    let mut best = None;
    for (i, &s) in scores.iter().enumerate() {
        if best.is_none_or(|(_, b)| s > b) {
            best = Some((i, s));
        }
    }
    best.map(|(i, _)| i)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn novelty_of_a_repeated_input_falls_as_the_predictor_trains() {
        let mut rnd = Rnd::new(4, 32, 8, 1e-2, 7);
        let x = vec![0.5, -1.0, 0.25, 2.0];
        let before = rnd.novelty(&x);
        let mut last = before;
        for round in 0..10 {
            for _ in 0..20 {
                rnd.train(std::slice::from_ref(&x));
            }
            let now = rnd.novelty(&x);
            assert!(now < last, "round {round}: {now} !< {last}");
            last = now;
        }
        assert!(last < before / 100.0, "{last} vs {before}");
        // An input far from the trained one stays novel.
        assert!(rnd.novelty(&[-2.0, 1.0, -1.5, -2.0]) > 10.0 * last);
    }

    /// The loss `train` reports is the novelty before the step, the hand-written
    /// gradient matches central finite differences, and a step lowers the loss.
    #[test]
    fn train_reports_the_loss_and_follows_the_gradient() {
        let mut rnd = Rnd::new(3, 5, 2, 1e-3, 1);
        let batch = vec![vec![0.1, 0.2, -0.3], vec![1.0, -0.5, 0.0]];
        let mean = (rnd.novelty(&batch[0]) + rnd.novelty(&batch[1])) / 2.0;
        let (loss, grad) = rnd.gradient(&batch);
        assert!((loss - mean).abs() < 1e-12);
        let h = 1e-6;
        for (i, &g) in grad.iter().enumerate() {
            let mut plus = rnd.clone();
            plus.predictor.params[i] += h;
            let mut minus = rnd.clone();
            minus.predictor.params[i] -= h;
            let numeric = (plus.gradient(&batch).0 - minus.gradient(&batch).0) / (2.0 * h);
            assert!((numeric - g).abs() < 1e-6, "parameter {i}: {numeric} vs {g}");
        }
        assert!((rnd.train(&batch) - mean).abs() < 1e-12);
        let after = (rnd.novelty(&batch[0]) + rnd.novelty(&batch[1])) / 2.0;
        assert!(after < mean, "{after} !< {mean}");
        assert_eq!(rnd.train(&[]), 0.0);
    }

    #[test]
    fn same_seed_same_scores() {
        let mut a = Rnd::new(2, 8, 4, 1e-3, 3);
        let mut b = Rnd::new(2, 8, 4, 1e-3, 3);
        a.train(&[vec![1.0, 2.0]]);
        b.train(&[vec![1.0, 2.0]]);
        assert_eq!(a.novelty(&[0.3, 0.4]).to_bits(), b.novelty(&[0.3, 0.4]).to_bits());
        assert_ne!(a.novelty(&[0.3, 0.4]), Rnd::new(2, 8, 4, 1e-3, 4).novelty(&[0.3, 0.4]));
    }

    #[test]
    fn argmax_picks_the_first_largest() {
        assert_eq!(argmax(&[0.1, 0.7, 0.7, 0.2]), Some(1));
        assert_eq!(argmax(&[]), None);
        assert_eq!(argmax(&[0.1, f64::NAN]), None);
    }

    /// The chosen candidate is the one the predictor has not seen.
    #[test]
    fn the_unseen_candidate_is_the_most_novel() {
        let mut rnd = Rnd::new(2, 16, 8, 1e-2, 11);
        let seen = vec![0.0, 0.0];
        for _ in 0..300 {
            rnd.train(std::slice::from_ref(&seen));
        }
        let candidates = [seen.clone(), vec![0.05, 0.0], vec![1.5, -1.5], seen];
        let scores: Vec<f64> = candidates.iter().map(|c| rnd.novelty(c)).collect();
        assert_eq!(argmax(&scores), Some(2), "{scores:?}");
    }
}
