//! `sensloc.v1.Localization/Localize` over one HTTP/2 channel (requests are multiplexed).

use futures_util::future::BoxFuture;
use sensloc::server::proto::v1::localization_client::LocalizationClient;
use tonic::transport::Channel;

use super::{Outcome, Sender, StatusClass, Workload};

pub struct GrpcSender {
    client: LocalizationClient<Channel>,
    workload: Workload,
}

impl GrpcSender {
    pub async fn connect(authority: &str, workload: Workload) -> anyhow::Result<Self> {
        let channel = tonic::transport::Endpoint::from_shared(format!("http://{authority}"))?
            .tcp_nodelay(true)
            .connect()
            .await
            .map_err(|e| anyhow::anyhow!("connecting to grpc://{authority}: {e}"))?;
        let client = LocalizationClient::new(channel).max_decoding_message_size(64 << 20).max_encoding_message_size(64 << 20);
        Ok(Self { client, workload })
    }
}

impl Sender for GrpcSender {
    fn send(&self, i: u64) -> BoxFuture<'static, Outcome> {
        let req = self.workload.grpc[(i % self.workload.grpc.len() as u64) as usize].clone();
        let mut client = self.client.clone();
        Box::pin(async move {
            match client.localize(req).await {
                Ok(r) => Outcome { stages_ms: r.into_inner().timing_ms.into_iter().collect(), ..Outcome::of(StatusClass::Ok) },
                Err(s) => match StatusClass::from_grpc(s.code()) {
                    StatusClass::Rejected => {
                        let m = |k: &str| s.metadata().get(k).and_then(|v| v.to_str().ok()).map(str::to_owned);
                        Outcome::rejected(super::retry_after_from(m("grpc-retry-pushback-ms").as_deref(), m("retry-after").as_deref()))
                    }
                    class => Outcome::of(class),
                },
            }
        })
    }
}
