//! The iceoryx2 side of a run: one node, the observation service (all simulators publish,
//! the runtime subscribes) and one job service per simulator.
//!
//! Delivery is lossless by construction: safe overflow is off and publishers retry until
//! delivered, so a slow runtime slows the simulators down instead of silently recycling
//! their oldest batches (iceoryx2's default).
//!
//! Crash hygiene: [`Transport::create`] first removes the resources of dead nodes (a
//! runtime or simulator killed by `kill -9` leaves its node, its services and their
//! `/dev/shm` segments behind), then refuses a run id whose services a live runtime holds
//! ([`TransportError::RunIdInUse`]) instead of failing deep inside iceoryx2.

use iceoryx2::node::NodeView;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::builder::publish_subscribe::PublishSubscribeCreateError;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;
use lumos_wire::{BatchHeader, JobHeader, ServiceNames, JOB_BUFFER, OBS_BUFFER};

/// Errors of setting up or using the transport. iceoryx2's own errors are kept as text
/// because their types are generic over the service and payload types.
#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    /// Creating the node failed.
    #[error("cannot create iceoryx2 node: {0}")]
    Node(String),
    /// Creating a service failed (e.g. a second runtime on the same run id).
    #[error("cannot create service {service}: {message}")]
    Service {
        /// Service name.
        service: String,
        /// Cause.
        message: String,
    },
    /// Creating a port failed.
    #[error("cannot create {port} on {service}: {message}")]
    Port {
        /// "publisher" or "subscriber".
        port: &'static str,
        /// Service name.
        service: String,
        /// Cause.
        message: String,
    },
    /// Another live runtime serves this run id (a second `lumos calibrate --run-id` of the
    /// same name).
    #[error("run id '{run_id}' is in use: service {service} is held by a live runtime (pid {pid}); pick another --run-id or stop that run")]
    RunIdInUse {
        /// The run id.
        run_id: String,
        /// The service that exists.
        service: String,
        /// Process id of a live node attached to it (0 when unknown).
        pid: i64,
    },
    /// The services of this run id exist, no live process holds them, and dead-node
    /// cleanup could not remove them (permissions, or resources altered by hand).
    #[error("run id '{run_id}': stale service {service} could not be removed ({dead} dead nodes cleaned, {failed} failed); remove /tmp/iceoryx2 and /dev/shm/iox2_* of that run or pick another --run-id")]
    StaleService {
        /// The run id.
        run_id: String,
        /// The service.
        service: String,
        /// Dead nodes cleaned up before the check.
        dead: u64,
        /// Dead nodes whose cleanup failed.
        failed: u64,
    },
    /// Sending or receiving failed.
    #[error("iceoryx2 {op} on {service} failed: {message}")]
    Io {
        /// "send", "loan" or "receive".
        op: &'static str,
        /// Service name.
        service: String,
        /// Cause.
        message: String,
    },
}

/// Node name of a runtime (simulators are `lumos-sim-<id>`).
const RUNTIME_NODE: &str = "lumos-runtime";

type ObsService = PortFactory<ipc::Service, [f32], BatchHeader>;
type JobService = PortFactory<ipc::Service, [f32], JobHeader>;

/// What [`Transport::create`] found and removed of earlier, crashed runs.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct StaleCleanup {
    /// Dead nodes (processes gone without cleaning up) whose resources were removed.
    pub dead_nodes_cleaned: u64,
    /// Dead nodes still present after the cleanup (another user's, or in cleanup by
    /// another process).
    pub dead_nodes_failed: u64,
}

/// Dead nodes (processes gone without cleaning up) visible to this process.
fn count_dead_nodes() -> u64 {
    let mut n = 0;
    let _ = Node::<ipc::Service>::list(Config::global_config(), |s| {
        if matches!(s, NodeState::Dead(_)) {
            n += 1;
        }
        CallbackProgression::Continue
    });
    n
}

/// Services (their names) of iceoryx2 on this machine whose name starts with `prefix`
/// (e.g. `lumos/` or `lumos/<run_id>/`), for leak checks.
pub fn services_with_prefix(prefix: &str) -> Result<Vec<String>, TransportError> {
    let mut out = Vec::new();
    ipc::Service::list(Config::global_config(), |s| {
        let name = s.static_details.name().as_str().to_string();
        if name.starts_with(prefix) {
            out.push(name);
        }
        CallbackProgression::Continue
    })
    .map_err(|e| TransportError::Service { service: format!("{prefix}*"), message: format!("listing services: {e:?}") })?;
    out.sort();
    Ok(out)
}

/// The runtime's ports of one run.
pub struct Transport {
    names: ServiceNames,
    stale: StaleCleanup,
    node: Node<ipc::Service>,
    _obs_service: ObsService,
    obs: Subscriber<ipc::Service, [f32], BatchHeader>,
    _job_services: Vec<JobService>,
    jobs: Vec<Publisher<ipc::Service, [f32], JobHeader>>,
}

/// A received observation batch; the sample stays in shared memory until dropped.
pub type BatchSample = iceoryx2::sample::Sample<ipc::Service, [f32], BatchHeader>;

impl Transport {
    /// Creates the node and the services of run `names` for `sims` simulators. Stale
    /// resources of dead nodes (an earlier run that crashed) are removed first.
    pub fn create(names: ServiceNames, sims: usize) -> Result<Self, TransportError> {
        // iceoryx2 warns on every start that no config file exists; defaults are intended here.
        iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
        // A crashed earlier run (kill -9 of a runtime together with its simulators) leaves
        // its nodes, services and shared-memory segments behind. iceoryx2 removes dead
        // nodes' resources when a node is created (its default config); counting the dead
        // before and after makes that visible, and the explicit call covers a config that
        // turned it off.
        let dead_before = count_dead_nodes();
        let node_name = NodeName::new(RUNTIME_NODE).map_err(|e| TransportError::Node(format!("{e:?}")))?;
        let node = NodeBuilder::new()
            .name(&node_name)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(|e| TransportError::Node(format!("{e:?}")))?;
        let _ = node.try_cleanup_dead_nodes();
        let dead_after = count_dead_nodes();
        let stale = StaleCleanup { dead_nodes_cleaned: dead_before.saturating_sub(dead_after), dead_nodes_failed: dead_after };

        let obs_name = names.obs();
        let svc_err = |service: &str, e: String| TransportError::Service { service: service.to_string(), message: e };
        let obs_sn: ServiceName = obs_name.as_str().try_into().map_err(|e| svc_err(&obs_name, format!("{e:?}")))?;
        let stale = Self::check_run_id_free(&node, &names, &obs_sn, stale)?;
        let obs_service = node
            .service_builder(&obs_sn)
            .publish_subscribe::<[f32]>()
            .user_header::<BatchHeader>()
            .max_publishers(sims + 1)
            .max_subscribers(2)
            .max_nodes(sims + 4)
            .subscriber_max_buffer_size(OBS_BUFFER)
            .history_size(0)
            .enable_safe_overflow(false)
            .create()
            .map_err(|e| match e {
                // Lost a race with another runtime starting on the same run id.
                PublishSubscribeCreateError::AlreadyExists | PublishSubscribeCreateError::IsBeingCreatedByAnotherInstance => {
                    TransportError::RunIdInUse { run_id: names.run_id().to_string(), service: obs_name.clone(), pid: 0 }
                }
                e => svc_err(&obs_name, format!("{e:?}")),
            })?;
        let obs = obs_service
            .subscriber_builder()
            .buffer_size(OBS_BUFFER)
            .create()
            .map_err(|e| TransportError::Port { port: "subscriber", service: obs_name.clone(), message: format!("{e:?}") })?;

        let mut job_services = Vec::with_capacity(sims);
        let mut jobs = Vec::with_capacity(sims);
        for sim in 0..sims {
            let name = names.jobs(sim as u32);
            let svc = node
                .service_builder(&name.as_str().try_into().map_err(|e| svc_err(&name, format!("{e:?}")))?)
                .publish_subscribe::<[f32]>()
                .user_header::<JobHeader>()
                .max_publishers(1)
                .max_subscribers(1)
                .max_nodes(3)
                .subscriber_max_buffer_size(JOB_BUFFER)
                .history_size(0)
                .enable_safe_overflow(false)
                .create()
                .map_err(|e| svc_err(&name, format!("{e:?}")))?;
            let publisher = svc
                .publisher_builder()
                .initial_max_slice_len(4096)
                .allocation_strategy(AllocationStrategy::PowerOfTwo)
                .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
                .create()
                .map_err(|e| TransportError::Port { port: "publisher", service: name.clone(), message: format!("{e:?}") })?;
            job_services.push(svc);
            jobs.push(publisher);
        }
        Ok(Self { names, stale, node, _obs_service: obs_service, obs, _job_services: job_services, jobs })
    }

    /// Fails when the run's observation service already exists: held by a live runtime (a
    /// second runtime on this run id), or stale and not removable. Simulators of a runtime
    /// killed a moment ago may still be attached; they exit within a second or two (they
    /// watch their parent), so they are waited for, up to 10 s.
    fn check_run_id_free(node: &Node<ipc::Service>, names: &ServiceNames, obs: &ServiceName, mut stale: StaleCleanup) -> Result<StaleCleanup, TransportError> {
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(10);
        loop {
            let details = ipc::Service::details(obs, Config::global_config(), MessagingPattern::PublishSubscribe)
                .map_err(|e| TransportError::Service { service: names.obs(), message: format!("reading service details: {e:?}") })?;
            let Some(details) = details else {
                return Ok(stale);
            };
            let mut runtime_pid = None;
            let mut others_alive = false;
            for n in details.dynamic_details.iter().flat_map(|d| d.nodes.iter()) {
                if let NodeState::Alive(v) = n {
                    let d = v.details().as_ref();
                    let pid = d.map(|d| d.process_id().value() as i64).unwrap_or(0);
                    if d.is_some_and(|d| d.name().as_str() == RUNTIME_NODE) {
                        runtime_pid = Some(pid);
                    } else {
                        others_alive = true;
                    }
                }
            }
            if let Some(pid) = runtime_pid {
                return Err(TransportError::RunIdInUse { run_id: names.run_id().to_string(), service: names.obs(), pid });
            }
            if std::time::Instant::now() > deadline {
                if others_alive {
                    return Err(TransportError::RunIdInUse { run_id: names.run_id().to_string(), service: names.obs(), pid: 0 });
                }
                return Err(TransportError::StaleService {
                    run_id: names.run_id().to_string(),
                    service: names.obs(),
                    dead: stale.dead_nodes_cleaned,
                    failed: stale.dead_nodes_failed,
                });
            }
            std::thread::sleep(std::time::Duration::from_millis(200));
            let c = node.try_cleanup_dead_nodes();
            stale.dead_nodes_cleaned += c.cleanups;
        }
    }

    /// What was cleaned up of crashed earlier runs when this transport was created.
    pub fn stale_cleanup(&self) -> StaleCleanup {
        self.stale
    }

    /// The run's service names.
    pub fn names(&self) -> &ServiceNames {
        &self.names
    }

    /// The node (for dead-node checks).
    pub fn node(&self) -> &Node<ipc::Service> {
        &self.node
    }

    /// Sends a job with `payload` to simulator `sim`.
    pub fn send_job(&self, sim: usize, header: JobHeader, payload: &[f32]) -> Result<(), TransportError> {
        let name = || self.names.jobs(sim as u32);
        let publisher = &self.jobs[sim];
        let mut sample = publisher
            .loan_slice_uninit(payload.len())
            .map_err(|e| TransportError::Io { op: "loan", service: name(), message: format!("{e:?}") })?;
        *sample.user_header_mut() = header;
        let sample = sample.write_from_slice(payload);
        sample
            .send()
            .map_err(|e| TransportError::Io { op: "send", service: name(), message: format!("{e:?}") })?;
        Ok(())
    }

    /// Next observation batch, if any.
    pub fn receive(&self) -> Result<Option<BatchSample>, TransportError> {
        self.obs
            .receive()
            .map_err(|e| TransportError::Io { op: "receive", service: self.names.obs(), message: format!("{e:?}") })
    }
}
