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
        pub fn bimrl_opcount_timing(on: i32);
        pub fn bimrl_opcount_table(buf: *mut u8, len: usize, top: usize) -> usize;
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

/// Starts (clearing the table) or stops timing each outermost call by
/// name, backward nodes included (while the counter is enabled).
pub fn timing(on: bool) {
    // SAFETY: sets an atomic (and clears a mutex-guarded map).
    #[allow(unsafe_code)]
    unsafe {
        ffi::bimrl_opcount_timing(i32::from(on))
    }
}

/// One row of the timing table.
#[derive(Clone, Debug, PartialEq)]
pub struct OpTime {
    /// Operator or autograd node name (`aten::mm`, `MmBackward0`).
    pub name: String,
    /// Outermost calls.
    pub calls: u64,
    /// Wall time in them.
    pub time: std::time::Duration,
}

/// The `top` operators by time since timing started.
pub fn table(top: usize) -> Vec<OpTime> {
    let mut buf = vec![0u8; 1 << 16];
    loop {
        // SAFETY: the C side writes at most `buf.len()` bytes into `buf`.
        #[allow(unsafe_code)]
        let need = unsafe { ffi::bimrl_opcount_table(buf.as_mut_ptr(), buf.len(), top) };
        if need < buf.len() {
            buf.truncate(need);
            break;
        }
        buf = vec![0u8; need + 1];
    }
    String::from_utf8_lossy(&buf)
        .lines()
        .filter_map(|line| {
            let mut f = line.split('\t');
            let raw = f.next()?;
            let name = raw
                .strip_prefix("autograd::engine::evaluate_function: ")
                .unwrap_or(raw)
                .to_owned();
            let calls = f.next()?.parse().ok()?;
            let nanos = f.next()?.parse().ok()?;
            Some(OpTime {
                name,
                calls,
                time: std::time::Duration::from_nanos(nanos),
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use tch::{Device, Kind, Tensor};

    // One test: the counter and the table are process-wide, so parallel
    // tests would count each other's ops.
    #[test]
    fn counts_outer_ops_and_times_them_by_name() {
        let a = Tensor::ones([4, 4], (Kind::Float, Device::Cpu));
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
        assert_eq!(super::count(), after_off, "a disabled counter counted");

        let w = Tensor::ones([8, 8], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        super::enable();
        super::timing(true);
        let loss = w.matmul(&w).sum(Kind::Float);
        loss.backward();
        super::timing(false);
        super::disable();
        let rows = super::table(100);
        let calls = |name: &str| rows.iter().find(|r| r.name == name).map_or(0, |r| r.calls);
        assert_eq!(calls("aten::matmul"), 1, "{rows:?}");
        assert_eq!(calls("MmBackward0"), 1, "{rows:?}");
    }
}
