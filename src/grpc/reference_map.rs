//! `changedet.v1.ReferenceMap`: each method calls one use case.

use tokio_stream::StreamExt;
use tonic::{Request, Response, Status, Streaming};

use super::convert;
use super::pb;
use super::pb::reference_map_server::ReferenceMap;
use crate::error::Error;
use crate::service::{Batch, Caller, Service};

/// The gRPC face of the reference map.
pub struct ReferenceMapApi {
    service: Service,
}

impl ReferenceMapApi {
    /// Serves `service`.
    pub fn new(service: Service) -> Self {
        Self { service }
    }
}

type Reply<T> = Result<Response<T>, Status>;

/// Why a registration stream could not be read on: a message over the transport limit (tonic's
/// OUT_OF_RANGE) is the payload refusal the HTTP batch gives too; anything else a broken stream.
fn stream_break(status: &Status, service: &Service) -> Error {
    if status.code() == tonic::Code::OutOfRange {
        Error::PayloadTooLarge { what: "a stream message".into(), limit: super::message_limit(service) }
    } else {
        Error::MalformedRequest(format!("the stream broke off: {}", status.message()))
    }
}

/// The deadline a client set on its call (`grpc-timeout`: at most 8 digits and a unit, H M S m u or n), if
/// any and well-formed; tonic enforces it too, so a batch must answer before it.
fn client_deadline(metadata: &tonic::metadata::MetadataMap) -> Option<std::time::Duration> {
    let value = metadata.get("grpc-timeout")?.to_str().ok()?;
    let (digits, unit) = value.split_at(value.len().checked_sub(1)?);
    if digits.is_empty() || digits.len() > 8 || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    let n: u64 = digits.parse().ok()?;
    use std::time::Duration;
    Some(match unit {
        "H" => Duration::from_secs(n * 3600),
        "M" => Duration::from_secs(n * 60),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return None,
    })
}

fn optional(limit: u32) -> Option<u32> {
    (limit != 0).then_some(limit)
}

#[tonic::async_trait]
impl ReferenceMap for ReferenceMapApi {
    async fn create_site(&self, request: Request<pb::CreateSiteRequest>) -> Reply<pb::Site> {
        let m = request.into_inner();
        let camera = m.camera.map(convert::camera).transpose().map_err(Error::from)?;
        let site = self.service.create_site(&Caller::anonymous(), &m.id, &m.name, camera).await?;
        Ok(Response::new(convert::site(site)))
    }

    async fn get_site(&self, request: Request<pb::GetSiteRequest>) -> Reply<pb::Site> {
        let site = self.service.get_site(&Caller::anonymous(), &request.into_inner().site_id).await?;
        Ok(Response::new(convert::site(site)))
    }

    async fn list_sites(&self, _request: Request<pb::ListSitesRequest>) -> Reply<pb::ListSitesResponse> {
        let sites = self.service.list_sites(&Caller::anonymous()).await?;
        Ok(Response::new(pb::ListSitesResponse { sites: sites.into_iter().map(convert::site).collect() }))
    }

    async fn register_reference(
        &self,
        request: Request<pb::RegisterReferenceRequest>,
    ) -> Reply<pb::RegisterReferenceResponse> {
        let m = request.into_inner();
        let site = m.site_id.clone();
        let reference =
            self.service.register_reference(&Caller::anonymous(), &site, convert::register_input(m)).await?;
        Ok(Response::new(pb::RegisterReferenceResponse { reference: Some(convert::reference(reference)) }))
    }

    async fn register_references(
        &self,
        request: Request<Streaming<pb::RegisterReferenceRequest>>,
    ) -> Reply<pb::RegisterReferencesResponse> {
        let caller = Caller::anonymous();
        // The clock starts with the call, as the transport's does, and the client's deadline counts too.
        let time = self.service.batch_time_limit(client_deadline(request.metadata()));
        let mut stream = request.into_inner();
        let Some(first) = stream.next().await.transpose()? else {
            return Err(Error::MalformedRequest("the stream holds no registration".into()).into());
        };
        let site = first.site_id.clone();
        let mut batch = Batch::start(&self.service, &caller, &site, time)?;
        let mut next = Some(first);
        let mut read = Ok(());
        while let Some(m) = next.take() {
            let item = if m.site_id == site {
                Ok(convert::register_input(m))
            } else {
                Err(Error::from(crate::domain::Invalid::new(
                    "site_id",
                    format!("every item of a stream must name site {site}, got {:?}", m.site_id),
                )))
            };
            if !batch.add(item).await {
                read = Err(batch.time_limit().error());
                break;
            }
            match batch.time_limit().within(async { Ok(stream.next().await) }).await.map(Option::transpose) {
                Ok(Ok(following)) => next = following,
                Ok(Err(status)) => read = Err(stream_break(&status, &self.service)),
                Err(out_of_time) => read = Err(out_of_time),
            }
        }
        let outcome = batch.finish_after(read)?;
        let results: Vec<pb::ItemResult> = outcome.items.into_iter().map(convert::item_result).collect();
        let registered =
            results.iter().filter(|r| matches!(r.outcome, Some(pb::item_result::Outcome::Reference(_)))).count() as u32;
        Ok(Response::new(pb::RegisterReferencesResponse {
            failed: results.len() as u32 - registered,
            registered,
            results,
            aborted: outcome.aborted.as_ref().map(convert::item_error),
        }))
    }

    async fn list_references(&self, request: Request<pb::ListReferencesRequest>) -> Reply<pb::ListReferencesResponse> {
        let m = request.into_inner();
        let (references, next) = self
            .service
            .list_references(&Caller::anonymous(), &m.site_id, Some(&m.run_id), Some(&m.page_token), optional(m.limit))
            .await?;
        Ok(Response::new(pb::ListReferencesResponse {
            references: references.into_iter().map(convert::reference).collect(),
            next_page_token: next.unwrap_or_default(),
        }))
    }

    async fn query_references(
        &self,
        request: Request<pb::QueryReferencesRequest>,
    ) -> Reply<pb::QueryReferencesResponse> {
        let m = request.into_inner();
        let found = self
            .service
            .query_references(&Caller::anonymous(), &m.site_id, (m.x, m.y), m.radius_m, optional(m.limit))
            .await?;
        Ok(Response::new(pb::QueryReferencesResponse {
            references: found
                .into_iter()
                .map(|n| pb::NearbyReference {
                    reference: Some(convert::reference(n.reference)),
                    distance_m: n.distance_m,
                })
                .collect(),
        }))
    }

    async fn get_reference_image(&self, request: Request<pb::GetReferenceImageRequest>) -> Reply<pb::ReferenceImage> {
        let m = request.into_inner();
        let reference = self.service.get_reference(&Caller::anonymous(), &m.site_id, &m.reference_id).await?;
        let bytes = self.service.reference_image(&reference).await?;
        Ok(Response::new(pb::ReferenceImage {
            content_type: reference.format.content_type().to_owned(),
            reference: Some(convert::reference(reference)),
            image: bytes.to_vec(),
        }))
    }

    async fn list_runs(&self, request: Request<pb::ListRunsRequest>) -> Reply<pb::ListRunsResponse> {
        let runs = self.service.list_runs(&Caller::anonymous(), &request.into_inner().site_id).await?;
        Ok(Response::new(pb::ListRunsResponse { runs: runs.into_iter().map(convert::run).collect() }))
    }

    async fn delete_run(&self, request: Request<pb::DeleteRunRequest>) -> Reply<pb::DeleteRunResponse> {
        let m = request.into_inner();
        let deleted = self.service.delete_run(&Caller::anonymous(), &m.site_id, &m.run_id).await?;
        Ok(Response::new(pb::DeleteRunResponse { deleted }))
    }

    async fn pair(&self, request: Request<pb::PairRequest>) -> Reply<pb::PairResponse> {
        let m = request.into_inner();
        let overrides = convert::pairing_overrides(m.options);
        let outcome = self.service.pair(&Caller::anonymous(), &m.site_id, convert::pose(m.pose), &overrides).await?;
        Ok(Response::new(pb::PairResponse {
            matched: Some(convert::paired(outcome.matched)),
            rule: outcome.rule.as_str().to_owned(),
            sequence: outcome.sequence.into_iter().map(convert::paired).collect(),
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::client_deadline;
    use std::time::Duration;

    #[test]
    fn a_client_deadline_is_read_from_grpc_timeout() {
        let with = |value: &str| {
            let mut metadata = tonic::metadata::MetadataMap::new();
            metadata.insert("grpc-timeout", value.parse().unwrap());
            client_deadline(&metadata)
        };
        assert_eq!(with("10S"), Some(Duration::from_secs(10)));
        assert_eq!(with("1500m"), Some(Duration::from_millis(1500)));
        assert_eq!(with("2H"), Some(Duration::from_secs(7200)));
        assert_eq!(with("99999999n"), Some(Duration::from_nanos(99_999_999)));
        for malformed in ["S", "10", "10s", "123456789S", "-1S", "1.5S"] {
            assert_eq!(with(malformed), None, "{malformed}");
        }
        assert_eq!(client_deadline(&tonic::metadata::MetadataMap::new()), None);
    }
}
