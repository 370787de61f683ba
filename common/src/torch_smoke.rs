//! A tiny libtorch round trip, used by a test and by `minigrid --version`-style
//! diagnostics, proving that tch links and runs from a fresh clone.

use tch::{Device, Kind, Tensor};

/// `sum(arange(n) * 2)` computed by libtorch on the CPU.
pub fn doubled_arange_sum(n: i64) -> Result<f64, tch::TchError> {
    let t = Tensor::f_arange(n, (Kind::Float, Device::Cpu))?;
    let doubled = t.f_mul_scalar(2.0)?;
    doubled.f_sum(Kind::Double)?.f_double_value(&[])
}

/// The libtorch intra-op thread count in force.
pub fn intra_op_threads() -> i32 {
    tch::get_num_threads()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn libtorch_links_and_computes() {
        tch::set_num_threads(1);
        let sum = doubled_arange_sum(10).expect("libtorch runs");
        assert_eq!(sum, 90.0);
        assert_eq!(intra_op_threads(), 1);
    }
}
