//! The iceoryx2 side of a run: one node, the observation service (all simulators publish,
//! the runtime subscribes) and one job service per simulator.
//!
//! Delivery is lossless by construction: safe overflow is off and publishers retry until
//! delivered, so a slow runtime slows the simulators down instead of silently recycling
//! their oldest batches (iceoryx2's default).

use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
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

type ObsService = PortFactory<ipc::Service, [f32], BatchHeader>;
type JobService = PortFactory<ipc::Service, [f32], JobHeader>;

/// The runtime's ports of one run.
pub struct Transport {
    names: ServiceNames,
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
        let node_name = NodeName::new("lumos-runtime").map_err(|e| TransportError::Node(format!("{e:?}")))?;
        let node = NodeBuilder::new()
            .name(&node_name)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(|e| TransportError::Node(format!("{e:?}")))?;
        let _ = node.try_cleanup_dead_nodes();

        let obs_name = names.obs();
        let svc_err = |service: &str, e: String| TransportError::Service { service: service.to_string(), message: e };
        let obs_service = node
            .service_builder(&obs_name.as_str().try_into().map_err(|e| svc_err(&obs_name, format!("{e:?}")))?)
            .publish_subscribe::<[f32]>()
            .user_header::<BatchHeader>()
            .max_publishers(sims + 1)
            .max_subscribers(2)
            .max_nodes(sims + 4)
            .subscriber_max_buffer_size(OBS_BUFFER)
            .history_size(0)
            .enable_safe_overflow(false)
            .create()
            .map_err(|e| svc_err(&obs_name, format!("{e:?}")))?;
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
        Ok(Self { names, node, _obs_service: obs_service, obs, _job_services: job_services, jobs })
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
