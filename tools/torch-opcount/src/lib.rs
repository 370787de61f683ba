//! Counts libtorch operator calls, so a profile can say how many dispatches
//! each section of an update costs: on this model (many tiny tensors) the op
//! count, not the FLOPs, sets the speed on CPU (ARCHITECTURE.md, "Performance").
//!
//! A global `RecordFunction` observer (C++, `src/opcount.cpp`) counts each
//! thread's outermost operator calls. Observing slows every op, so timings
//! must come from a pass with the counter [`disable`]d.

#[allow(unsafe_code)]
mod ffi {
    extern "C" {
        pub fn bimrl_opcount_enable();
        pub fn bimrl_opcount_disable();
        pub fn bimrl_opcount_get() -> u64;
    }
}

/// Starts counting (installs the observer on first use).
pub fn enable() {
    // SAFETY: the C functions take no arguments and only touch their own
    // atomics and libtorch's callback registry.
    #[allow(unsafe_code)]
    unsafe {
        ffi::bimrl_opcount_enable()
    }
}

/// Stops counting; the total is kept.
pub fn disable() {
    // SAFETY: as in `enable`.
    #[allow(unsafe_code)]
    unsafe {
        ffi::bimrl_opcount_disable()
    }
}

/// Operator calls counted so far (all threads, outermost calls only).
pub fn count() -> u64 {
    // SAFETY: reads an atomic.
    #[allow(unsafe_code)]
    unsafe {
        ffi::bimrl_opcount_get()
    }
}

#[cfg(test)]
mod tests {
    use tch::Tensor;

    #[test]
    fn counts_each_outer_op_once() {
        let a = Tensor::ones([4, 4], (tch::Kind::Float, tch::Device::Cpu));
        super::enable();
        let before = super::count();
        // Three outer ops; matmul and relu call other ops internally.
        let b = a.matmul(&a);
        let c = b.relu();
        let _d = &c + 1.0;
        let n = super::count() - before;
        super::disable();
        let after_off = super::count();
        let _e = a.matmul(&a);
        assert!((3..=4).contains(&n), "counted {n} outer ops for 3 calls");
        assert_eq!(
            super::count(),
            after_off,
            "a disabled counter still counted"
        );
    }
}
