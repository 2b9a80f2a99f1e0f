//! Runs indexed jobs on a fixed number of threads, one worker state per thread.

use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

use crate::Result;

/// Calls `job(&mut state, i)` for every `i` in `0..n` on `threads` threads, each with
/// its own `state` from `init`, and returns the results in index order. Results do not
/// depend on the thread count as long as `job` depends only on `i`. `progress` sees
/// the number of finished jobs. The first error (of `init` or of a job) is returned.
pub fn run_indexed<S, T: Send>(
    n: usize,
    threads: usize,
    init: &(dyn Fn() -> Result<S> + Sync),
    job: &(dyn Fn(&mut S, usize) -> Result<T> + Sync),
    progress: &(dyn Fn(usize) + Sync),
) -> Result<Vec<T>> {
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<(usize, Result<T>)>> = Mutex::new(Vec::with_capacity(n));
    let threads = threads.clamp(1, n.max(1));
    std::thread::scope(|scope| {
        for _ in 0..threads {
            scope.spawn(|| {
                let mut state = match init() {
                    Ok(state) => state,
                    Err(err) => {
                        results.lock().unwrap().push((usize::MAX, Err(err)));
                        return;
                    }
                };
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    if i >= n {
                        break;
                    }
                    let outcome = job(&mut state, i);
                    let mut results = results.lock().unwrap();
                    results.push((i, outcome));
                    progress(results.len());
                }
            });
        }
    });
    let mut results = results.into_inner().unwrap();
    results.sort_by_key(|(i, _)| *i);
    results.into_iter().map(|(_, r)| r).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Error;

    #[test]
    fn results_come_back_in_index_order_whatever_the_threads() {
        for threads in [1, 2, 7] {
            let squares = run_indexed(
                20,
                threads,
                &|| Ok(0usize),
                &|calls, i| {
                    *calls += 1;
                    Ok(i * i)
                },
                &|_| {},
            )
            .unwrap();
            assert_eq!(squares, (0..20).map(|i| i * i).collect::<Vec<_>>());
        }
    }

    #[test]
    fn the_first_error_is_returned() {
        let err = run_indexed(
            5,
            2,
            &|| Ok(()),
            &|_, i| if i == 3 { Err(Error::Training(format!("job {i}"))) } else { Ok(i) },
            &|_| {},
        )
        .unwrap_err();
        assert_eq!(err.to_string(), "training: job 3");
        let err =
            run_indexed::<(), usize>(5, 2, &|| Err(Error::Training("init".into())), &|_, i| Ok(i), &|_| {})
                .unwrap_err();
        assert_eq!(err.to_string(), "training: init");
    }
}
