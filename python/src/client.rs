//! `PriorClient`: a running fleet's `prior serve` asked from Python over the fleet's own
//! iceoryx2 channels, through the library's client (common/ipc/src/prior.rs), the one the
//! actors use: the same message layout, header check, wake-up protocol and domain check
//! (`PriorClient::expect_domain`), so a change of the wire format reaches Python with the
//! library. Seeds are derived as `Prior.sample` derives them (python/src/prior.rs), so a served
//! model answers exactly what the same model gives in-process.

use crate::arrays::{array, goal_rows, states_in, value_error};
use crate::env::{domain_arg, Domain};
use common::domain::{Domain as LibDomain, Point};
use common::ipc::{self, Ipc, MAX_ACTORS, MAX_PRIOR_BATCH};
use common::prior_model::derive_seed;
use iceoryx2::node::Node;
use numpy::ndarray::Ix2;
use numpy::{PyArray2, PyReadonlyArray2};
use pyo3::exceptions::{PyRuntimeError, PyTimeoutError, PyValueError};
use pyo3::prelude::*;
use std::time::{Duration, Instant};

/// The library client and its node. iceoryx2's `ipc` ports are not `Send`: they are used on
/// the thread that made them only ([`PriorClient::owned`] refuses every other thread with a
/// Python exception, and a drop elsewhere leaks them), and [`OnThisThread`] only lets the GIL
/// go while this thread waits.
struct Connection {
    client: ipc::PriorClient,
    _node: Node<Ipc>,
}

impl Connection {
    /// A client of fleet `fleet`'s prior on a node named `role`, refusing answers of a model
    /// for another environment than `domain`'s; `client_id` routes its wake-ups as an actor id.
    fn open(fleet: &str, role: &str, client_id: u32, domain: &LibDomain) -> anyhow::Result<Self> {
        anyhow::ensure!(
            (client_id as usize) < MAX_ACTORS,
            "client_id {client_id} must be below {MAX_ACTORS} (the fleet's actor id range)"
        );
        let node = ipc::open_node(fleet, 0, role)?;
        let mut client = ipc::PriorClient::new(&node, fleet, client_id)?;
        client.expect_domain(domain.environment_fingerprint());
        Ok(Connection {
            client,
            _node: node,
        })
    }
}

/// Lets a borrow of the connection into `Python::detach`, whose closure runs on the calling
/// thread (it releases the GIL, it does not move the work): the ports never change thread.
struct OnThisThread<'a>(&'a mut Connection);
// SAFETY: `Python::detach` runs its closure on the current thread; see above.
unsafe impl Send for OnThisThread<'_> {}

/// The prior's actions for `states` (the library's f32 answers widened exactly), asked in
/// requests of at most `MAX_PRIOR_BATCH` states toward `goal`; each request waits until
/// `timeout` after its send, and while no server is connected yet it is sent again until
/// `timeout` after the first. `Err(None)`: no answer in time.
fn ask(
    conn: &mut Connection,
    states: &[Point],
    seeds: &[u64],
    goal: Option<Point>,
    timeout: Duration,
    out: &mut Vec<f64>,
) -> Result<(), Option<anyhow::Error>> {
    conn.client.set_goal(goal);
    for (s, k) in states
        .chunks(MAX_PRIOR_BATCH)
        .zip(seeds.chunks(MAX_PRIOR_BATCH))
    {
        let first = Instant::now();
        loop {
            match conn.client.request(s, k, timeout).map_err(Some)? {
                Some(answer) => {
                    out.extend(answer.iter().flat_map(|a| [a[0] as f64, a[1] as f64]));
                    break;
                }
                // (an unconnected request returns at once: the first ones after the client is
                // made may find the server's connection not seen yet)
                None if first.elapsed() < timeout => std::thread::yield_now(),
                None => return Err(None),
            }
        }
    }
    Ok(())
}

#[pyclass(module = "mdn_priors._native")]
pub struct PriorClient {
    conn: std::mem::ManuallyDrop<Connection>,
    owner: std::thread::ThreadId,
    #[pyo3(get)]
    fleet: String,
    domain: LibDomain,
    timeout: Duration,
    /// Whether the served model is goal-conditioned (learned by the first answer): then a
    /// call without goals asks toward the domain's target goal, as `Prior.sample` does.
    #[pyo3(get)]
    goal_conditioned: bool,
}

// SAFETY: the ports are touched on the owner thread only: every method checks it first
// (`owned`), and `Drop` leaks them on any other thread; PyO3's borrow checking keeps the
// accesses of that one thread exclusive.
unsafe impl Send for PriorClient {}
unsafe impl Sync for PriorClient {}

impl Drop for PriorClient {
    fn drop(&mut self) {
        if std::thread::current().id() == self.owner {
            // SAFETY: dropped once, here.
            unsafe { std::mem::ManuallyDrop::drop(&mut self.conn) }
        }
    }
}

impl PriorClient {
    /// Refuses a call from another thread than the one that made the client.
    fn owned(&self) -> PyResult<()> {
        if std::thread::current().id() == self.owner {
            return Ok(());
        }
        Err(PyRuntimeError::new_err(format!(
            "this PriorClient of fleet {} was made on another thread: iceoryx2's ports stay on their thread; make one client per thread",
            self.fleet
        )))
    }

    fn sample_rows(
        &mut self,
        py: Python<'_>,
        states: &[Point],
        seeds: &[u64],
        goals: Option<&[Point]>,
    ) -> PyResult<Vec<f64>> {
        let mut out = Vec::with_capacity(2 * states.len());
        let timeout = self.timeout;
        let conn = OnThisThread(&mut *self.conn);
        let answers = &mut out;
        let target = self.goal_conditioned.then_some(self.domain.task.goal);
        let result = py.detach(move || {
            let conn = conn;
            match goals {
                None => ask(conn.0, states, seeds, target, timeout, answers),
                // One request per run of equal goals (a request carries one goal).
                Some(g) => {
                    let mut start = 0;
                    while start < states.len() {
                        let end = start + g[start..].iter().take_while(|x| **x == g[start]).count();
                        ask(
                            conn.0,
                            &states[start..end],
                            &seeds[start..end],
                            Some(g[start]),
                            timeout,
                            answers,
                        )?;
                        start = end;
                    }
                    Ok(())
                }
            }
        });
        match result {
            Ok(()) => Ok(out),
            Err(Some(e)) => Err(PyRuntimeError::new_err(format!("fleet {}: {e:#}", self.fleet))),
            Err(None) => Err(PyTimeoutError::new_err(format!(
                "fleet {}: no prior answered within {:.3} s: is `prior serve --fleet {}` running (scripts/fleet.sh status {})? A prior that stopped or is stalled does not answer",
                self.fleet,
                self.timeout.as_secs_f64(),
                self.fleet,
                self.fleet
            ))),
        }
    }
}

#[pymethods]
impl PriorClient {
    /// A client of fleet `fleet`'s prior for environment `domain`; asks once at the domain's
    /// start state, waiting up to `connect_timeout_s`, so that an unknown fleet, one whose
    /// prior does not answer, or one that serves a model of another domain is refused here.
    #[new]
    #[pyo3(signature = (fleet, domain, timeout_s, connect_timeout_s, client_id))]
    fn new(
        py: Python<'_>,
        fleet: &str,
        domain: &Bound<'_, PyAny>,
        timeout_s: f64,
        connect_timeout_s: f64,
        client_id: u32,
    ) -> PyResult<Self> {
        let domain = domain_arg(domain)?;
        for (name, v) in [
            ("timeout_s", timeout_s),
            ("connect_timeout_s", connect_timeout_s),
        ] {
            if !(v.is_finite() && v > 0.0 && v <= 3600.0) {
                return Err(PyValueError::new_err(format!(
                    "{name} is {v}: give seconds in (0, 3600]"
                )));
            }
        }
        let conn = Connection::open(fleet, "python-prior-client", client_id, &domain)
            .map_err(value_error)?;
        let mut me = PriorClient {
            conn: std::mem::ManuallyDrop::new(conn),
            owner: std::thread::current().id(),
            fleet: fleet.to_string(),
            domain,
            timeout: Duration::from_secs_f64(connect_timeout_s),
            goal_conditioned: false,
        };
        let start = [me.domain.task.start];
        if let Err(first) = me.sample_rows(py, &start, &[0], None) {
            // A goal-conditioned model refuses a request without a goal (the library's check):
            // asked toward the target goal it answers, and is one.
            if !first.is_instance_of::<PyRuntimeError>(py) {
                return Err(first);
            }
            me.goal_conditioned = true;
            if me.sample_rows(py, &start, &[0], None).is_err() {
                return Err(first);
            }
        }
        me.timeout = Duration::from_secs_f64(timeout_s);
        Ok(me)
    }

    /// One action per state `(n, 2)`, as `Prior.sample(states, seed, goals)` draws them.
    #[pyo3(signature = (states, seed=None, goals=None))]
    fn sample<'py>(
        &mut self,
        py: Python<'py>,
        states: PyReadonlyArray2<'py, f64>,
        seed: Option<u64>,
        goals: Option<PyReadonlyArray2<'py, f64>>,
    ) -> PyResult<Bound<'py, PyArray2<f64>>> {
        self.owned()?;
        let rows = states_in(&states, "states", &self.domain)?.to_vec();
        if rows.is_empty() {
            return Ok(array(py, Ix2(0, 2), Vec::new()));
        }
        let goals = match &goals {
            None => None,
            Some(_) if !self.goal_conditioned => {
                return Err(PyValueError::new_err(format!(
                    "goals given, but fleet {}'s prior is task-agnostic (trained without goal_conditioned): call it without goals",
                    self.fleet
                )))
            }
            Some(g) => Some(goal_rows(g, rows.len(), &self.domain)?.to_vec()),
        };
        let seed = seed.unwrap_or_else(rand::random);
        let seeds: Vec<u64> = (0..rows.len())
            .map(|i| derive_seed(seed, i as u64, 0))
            .collect();
        let out = self.sample_rows(py, &rows, &seeds, goals.as_deref())?;
        Ok(array(py, Ix2(rows.len(), 2), out))
    }

    /// Seconds a request waits for its answer before `TimeoutError`.
    #[getter]
    fn timeout_s(&self) -> f64 {
        self.timeout.as_secs_f64()
    }

    #[getter]
    fn domain(&self) -> Domain {
        Domain::from(&self.domain)
    }

    /// `PriorModel::version` of the served model's last answer.
    #[getter]
    fn version(&self) -> PyResult<u64> {
        self.owned()?;
        Ok(self.conn.client.answered_version())
    }

    fn __repr__(&self) -> String {
        format!(
            "PriorClient(fleet={:?}, domain={:?}, timeout_s={})",
            self.fleet,
            self.domain.name(),
            self.timeout.as_secs_f64()
        )
    }
}

/// The library client's own one-state round trips to fleet `fleet`'s prior, in microseconds
/// (`prior bench`'s loop over the state pool of `domain`, seeds `derive_seed(3, i, 0)`), for
/// `python -m mdn_priors.bench` to set beside `PriorClient.sample`'s in the same run.
#[pyfunction]
fn rust_client_roundtrips_us(
    py: Python<'_>,
    fleet: &str,
    domain: &Bound<'_, PyAny>,
    n: usize,
    client_id: u32,
) -> PyResult<Vec<f64>> {
    let domain = domain_arg(domain)?;
    py.detach(|| -> anyhow::Result<Vec<f64>> {
        let mut conn = Connection::open(fleet, "python-bench-client", client_id, &domain)?;
        let client = &mut conn.client;
        let pool = common::bench::prior_state_pool(&domain, 4096);
        let timeout = Duration::from_secs(2);
        let deadline = Instant::now() + Duration::from_secs(10);
        while client.request(&pool[..1], &[0], timeout)?.is_none() {
            anyhow::ensure!(
                Instant::now() < deadline,
                "fleet {fleet}: the prior does not answer"
            );
            std::thread::yield_now();
        }
        let mut out = Vec::with_capacity(n);
        for i in 0..n {
            let k = i % pool.len();
            let t = Instant::now();
            let answered = client
                .request(&pool[k..=k], &[derive_seed(3, i as u64, 0)], timeout)?
                .is_some();
            out.push(t.elapsed().as_secs_f64() * 1e6);
            anyhow::ensure!(
                answered,
                "fleet {fleet}: round trip {i} went unanswered in {timeout:?}"
            );
        }
        Ok(out)
    })
    .map_err(|e| PyRuntimeError::new_err(format!("{e:#}")))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PriorClient>()?;
    m.add_function(wrap_pyfunction!(rust_client_roundtrips_us, m)?)?;
    Ok(())
}
